"""Fruit-scene renderer: exact silhouettes, annotations that agree with the render, determinism."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from pycocotools import mask as mask_utils

from eval import fruit_scenes as fs
from eval.coco_io import object_annotations
from eval.render import BACKGROUND, OCCLUDER, Primitives, cast, pixel_rays
from quadric_slam.camera import Camera, look_at
from quadric_slam.ellipse import abs_angle_difference
from quadric_slam.ellipsoid import Ellipsoid, project_ellipsoids
from quadric_slam.iou import rasterize_ellipse


def _scene(seed: int, n_views: int = 2):
    rng = np.random.default_rng(seed)
    cluster = fs.sample_cluster(rng, 6, 12)
    K, poses = fs.sample_cameras(rng, cluster, n_views)
    return cluster, [Camera(K, fs.IMAGE_SIZE, fs.IMAGE_SIZE, c2w) for c2w in poses], rng


def _mask_ellipse(mask: np.ndarray) -> np.ndarray:
    """Ellipse from a mask's moments: centre = centroid, axes = 2 sqrt(eigenvalues of the covariance)."""
    v, u = np.nonzero(mask)
    pts = np.stack([u, v], 1).astype(float)
    c = pts.mean(0)
    cov = np.cov((pts - c).T, bias=True)
    w, vec = np.linalg.eigh(cov)
    return np.array([c[0], c[1], 2 * np.sqrt(w[1]), 2 * np.sqrt(w[0]), np.arctan2(vec[1, 1], vec[0, 1])])


@pytest.mark.parametrize("seed", [0, 1])
def test_lone_fruit_silhouette_is_the_projected_ellipse(seed):
    cluster, cams, _ = _scene(seed)
    for cam in cams:
        ellipses = project_ellipsoids(cluster.ellipsoids, cam)
        for i, e in enumerate(ellipses):
            ids = cast(cam, cluster.prims.only_ellipsoid(i)).object_ids
            mask = ids == 0
            # pixel-exact: a ray hits the ellipsoid iff the pixel centre lies in C* = P Q* P^T
            assert np.array_equal(mask, rasterize_ellipse(e, cam.width, cam.height))
            inside = (e[0] - e[2] > 1 and e[1] - e[2] > 1 and e[0] + e[2] < cam.width - 2
                      and e[1] + e[2] < cam.height - 2)
            if inside and mask.sum() > 150:
                fit = _mask_ellipse(mask)
                assert np.all(np.abs(fit[:4] - e[:4]) < 0.5), (fit, e)
                if e[2] - e[3] > 2:
                    assert abs_angle_difference(fit[4], e[4]) < np.deg2rad(5)


def test_fruit_without_occluders_are_inside_their_ellipses():
    cluster, cams, _ = _scene(3)
    for cam in cams:
        ids = cast(cam, cluster.prims.without_occluders()).object_ids
        assert not np.any(ids == OCCLUDER)
        ellipses = project_ellipsoids(cluster.ellipsoids, cam)
        union = np.zeros(ids.shape, bool)
        for i, e in enumerate(ellipses):
            whole = rasterize_ellipse(e, cam.width, cam.height)
            assert np.all(whole[ids == i])
            union |= whole
        assert np.array_equal(union, ids != BACKGROUND)


def test_culling_changes_nothing():
    cluster, cams, _ = _scene(4, 1)
    a, b = cast(cams[0], cluster.prims), cast(cams[0], cluster.prims, cull=False)
    assert np.array_equal(a.object_ids, b.object_ids)
    assert np.array_equal(a.kind, b.kind) and np.array_equal(a.index, b.index)
    np.testing.assert_allclose(a.depth[np.isfinite(a.depth)], b.depth[np.isfinite(b.depth)])


def test_leaf_facing_the_camera_is_the_scaled_lens():
    K = fs.intrinsics(200.0)
    cam = Camera(K, 128, 128, look_at([0, -1.0, 0], [0, 0, 0], [0, 0, 1]))
    # leaf in the plane y = 0, long axis along world x (image +u), width along world z (image -v)
    prims = Primitives(leaf_centers=np.zeros((1, 3)), leaf_e1=np.array([[1.0, 0, 0]]), leaf_e2=np.array([[0, 0, 1.0]]),
                       leaf_half_length=np.array([0.2]), leaf_half_width=np.array([0.08]))
    ids = cast(cam, prims).object_ids
    u, v = np.meshgrid(np.arange(128.0), np.arange(128.0))
    x = (u - 63.5) / 200.0 / 0.2  # depth 1 m: metres = pixels / f
    y = (63.5 - v) / 200.0 / 0.08
    lens = (np.abs(x) <= 1) & (np.abs(y) <= 1 - x * x)
    assert np.sum((ids == OCCLUDER) != lens) <= 2  # boundary pixels only (floating point at the edge)
    assert lens.sum() > 500


def test_capsule_hits_where_the_ray_passes_within_its_radius():
    K = fs.intrinsics(150.0, 64)
    cam = Camera(K, 64, 64, look_at([0.05, -0.8, 0.1], [0, 0, 0], [0, 0, 1]))
    p0, p1, r = np.array([-0.15, 0.05, -0.1]), np.array([0.2, -0.05, 0.12]), 0.03
    prims = Primitives(capsule_p0=p0[None], capsule_p1=p1[None], capsule_radius=np.array([r]))
    ids = cast(cam, prims).object_ids
    origin, dirs = pixel_rays(cam)
    d = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    seg = p0 + np.linspace(0, 1, 4001)[:, None] * (p1 - p0)  # dense points on the axis
    rel = seg - origin  # (S, 3)
    # distance from each pixel's ray to each axis point, minimised over the axis
    dist = np.sqrt(np.maximum((rel**2).sum(-1)[None, :] - (d @ rel.T) ** 2, 0)).min(axis=1)
    expected = (dist <= r).reshape(64, 64)
    assert np.sum((ids == OCCLUDER) != expected) <= 3
    assert expected.sum() > 100


def test_annotations_agree_with_the_render():
    cluster, cams, rng = _scene(5)
    for cam in cams:
        rgb, ids, ellipses = fs.render_view(cluster, cam, rng)
        assert rgb.shape == (128, 128, 3) and rgb.dtype == np.uint8
        anns = object_annotations(ids, ellipses, min_visibility=0.0)
        assert anns
        for ann in anns:
            i = ann["object_id"]
            mask = mask_utils.decode(ann["segmentation"]).astype(bool)
            assert np.array_equal(mask, ids == i)
            assert ann["area"] == mask.sum()
            x, y, w, h = ann["bbox"]
            vs, us = np.nonzero(mask)
            assert (x, y, w, h) == (us.min() - 0.5, vs.min() - 0.5, us.max() - us.min() + 1, vs.max() - vs.min() + 1)
            coco_box = mask_utils.toBbox(ann["segmentation"])
            np.testing.assert_allclose(coco_box - [0.5, 0.5, 0, 0], ann["bbox"])
            whole = rasterize_ellipse(np.array(ann["ellipse"]), 128, 128).sum()
            assert ann["visibility"] == pytest.approx(min(1.0, mask.sum() / whole))
            np.testing.assert_allclose(ann["ellipse"], ellipses[i])


def test_kinds_radii_and_cameras():
    rng = np.random.default_rng(7)
    for kind in fs.KINDS:
        r = fs.sample_radii(rng, kind)
        assert np.all((r >= 0.030 - 1e-12) & (r <= 0.050)) and r[0] > r[1] > r[2]
        assert r[0] / r[1] > 1.05 and r[1] / r[2] > 1.05  # triaxial: orientation defined
        assert (r[0] / r[2] > 1.25) == (kind in fs.ELONGATED)
        rot = fs.sample_rotation(rng, kind)
        np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-9)
        assert np.linalg.det(rot) > 0
    cluster, cams, _ = _scene(8, 4)
    for cam in cams:
        assert 0.3 - 1e-9 <= np.linalg.norm(cam.center) <= 1.5 + 1e-9
        u, v = cam.project(np.zeros(3))
        assert 32 < u < 96 and 32 < v < 96  # looking at the cluster
        e = project_ellipsoids(cluster.ellipsoids, cam)
        inside = (e[:, 0] > 0) & (e[:, 0] < 127) & (e[:, 1] > 0) & (e[:, 1] < 127)
        assert inside.mean() > 0.7
    # no fruit interpenetrate (bounding spheres apart)
    c, rmax = cluster.prims.centers, cluster.prims.radii.max(1)
    d = np.linalg.norm(c[:, None] - c[None], axis=-1) + np.eye(len(c)) * 10
    assert np.all(d >= rmax[:, None] + rmax[None] - 1e-9)


def _tree_bytes(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_generate_fruit_is_deterministic_and_consistent(tmp_path):
    args = ["--train-images", "5", "--test-images", "2", "--views-per-scene", "3", "--scenes-3d", "2",
            "--views-3d", "2", "--views-3d-10", "3", "--seed", "11"]
    assert fs.main(["--out", str(tmp_path / "a"), *args, "--workers", "1"]) == 0
    assert fs.main(["--out", str(tmp_path / "b"), *args, "--workers", "2"]) == 0
    a, b = _tree_bytes(tmp_path / "a"), _tree_bytes(tmp_path / "b")
    assert a == b  # same seed, same bytes, whatever the worker count
    assert "train/images/000004.png" in a and "test/images/000001.png" in a
    assert "scenes3d_2view/setting_01/view_001.png" in a and "scenes3d_3view/setting_01/view_002.png" in a

    train = json.loads(a["train/annotations.json"])
    assert [im["file_name"] for im in train["images"]] == [f"images/{i:06d}.png" for i in range(5)]
    assert all(ann["visibility"] >= fs.MIN_VISIBILITY for ann in train["annotations"])
    assert {ann["category_id"] for ann in train["annotations"]} == {1}

    # a 3D setting: gt.json keeps every ellipsoid; projecting it with poses.json gives the COCO ellipses
    root = tmp_path / "a" / "scenes3d_3view"
    coco = json.loads((root / "annotations.json").read_text())
    poses = json.loads((root / "setting_00" / "poses.json").read_text())
    gt = json.loads((root / "setting_00" / "gt.json").read_text())
    assert all(e["kind"] in fs.KINDS for e in gt["ellipsoids"])
    ells = [Ellipsoid(e["center"], e["radii"], e["rotation"]) for e in gt["ellipsoids"]]
    by_file = {im["file_name"]: im["id"] for im in coco["images"]}
    for view in poses["views"]:
        cam = Camera(poses["K"], poses["width"], poses["height"], view["camera_to_world"])
        proj = project_ellipsoids(ells, cam)
        anns = [x for x in coco["annotations"] if x["image_id"] == by_file[f"setting_00/{view['image']}"]]
        assert anns
        for ann in anns:
            np.testing.assert_allclose(ann["ellipse"], proj[ann["object_id"]], atol=1e-6)
            assert ann["kind"] == gt["ellipsoids"][ann["object_id"]]["kind"]
    # the 2-view setting's cameras are a subset of the 3-view setting's
    p2 = json.loads((tmp_path / "a" / "scenes3d_2view" / "setting_00" / "poses.json").read_text())
    assert p2["views"][0]["camera_to_world"] == poses["views"][0]["camera_to_world"]
    assert p2["views"][1]["camera_to_world"] == poses["views"][2]["camera_to_world"]


# reference of the default output, captured before --image-size / --domain-randomize / --val-images existed
_REFERENCE_ARGS = ["--train-images", "5", "--test-images", "2", "--val-images", "0", "--views-per-scene", "3",
                   "--scenes-3d", "2", "--views-3d", "2", "--views-3d-10", "3", "--seed", "11"]
_REFERENCE_PIXELS = "c2f2a735384877eda16c908a61e2063de9c54892e920dee5508e6d671f506e10"
_REFERENCE_ANNS = {"train": (39, 5885.916057, 25.832958), "test": (11, 1594.62699, 7.038944),
                   "scenes3d_3view": (37, 5904.451812, 28.6316)}


def test_default_output_is_unchanged(tmp_path):
    import hashlib

    import cv2

    assert fs.main(["--out", str(tmp_path), *_REFERENCE_ARGS, "--workers", "1"]) == 0
    h = hashlib.sha256()
    for p in sorted(tmp_path.rglob("*.png")):
        h.update(str(p.relative_to(tmp_path)).encode())
        h.update(np.ascontiguousarray(cv2.imread(str(p), cv2.IMREAD_UNCHANGED)).tobytes())
    assert h.hexdigest() == _REFERENCE_PIXELS
    for split, (n, ell_sum, vis_sum) in _REFERENCE_ANNS.items():
        anns = json.loads((tmp_path / split / "annotations.json").read_text())["annotations"]
        assert len(anns) == n
        assert sum(sum(a["ellipse"]) for a in anns) == pytest.approx(ell_sum, abs=1e-5)
        assert sum(a["visibility"] for a in anns) == pytest.approx(vis_sum, abs=1e-5)
    assert json.loads((tmp_path / "train" / "scenes.json").read_text())["width"] == 128


def _scaled(e: np.ndarray, s: float) -> np.ndarray:
    """An ellipse at 128 px seen at s x 128 px: pixel corners scale, centres sit at +0.5."""
    return np.column_stack([s * (e[:, 0] + 0.5) - 0.5, s * (e[:, 1] + 0.5) - 0.5, s * e[:, 2], s * e[:, 3], e[:, 4]])


@pytest.mark.parametrize("size", [256, 512])
def test_image_size_keeps_the_geometry(size):
    s = size / 128
    for split, n_min, primary, arc in (("train", 6, None, None), ("3d", 8, "pear", (120.0, 8.0))):
        c0, k0, p0 = fs._scene(3, split, 1, n_min, 20, 3, fs.RenderOptions(), primary, arc)
        c1, k1, p1 = fs._scene(3, split, 1, n_min, 20, 3, fs.RenderOptions(size), primary, arc)
        np.testing.assert_array_equal(c0.prims.centers, c1.prims.centers)
        assert all(np.array_equal(a, b) for a, b in zip(p0, p1))
        np.testing.assert_allclose(k1, [[k0[0, 0] * s, 0, (size - 1) / 2], [0, k0[1, 1] * s, (size - 1) / 2],
                                        [0, 0, 1]])
        for a, b in zip(p0, p1):
            e0 = project_ellipsoids(c0.ellipsoids, Camera(k0, 128, 128, a))
            e1 = project_ellipsoids(c1.ellipsoids, Camera(k1, size, size, b))
            np.testing.assert_allclose(e1, _scaled(e0, s), rtol=1e-9, atol=1e-7)


def test_image_size_in_the_files_and_only_3d(tmp_path):
    args = ["--train-images", "2", "--views-per-scene", "2", "--test-images", "0", "--scenes-3d", "1",
            "--views-3d", "2", "--views-3d-10", "0", "--seed", "5"]
    assert fs.main(["--out", str(tmp_path / "a"), *args]) == 0
    assert fs.main(["--out", str(tmp_path / "b"), *args, "--image-size", "256"]) == 0
    for sub in ("train/annotations.json", "scenes3d_2view/annotations.json"):
        a, b = (json.loads((tmp_path / r / sub).read_text()) for r in "ab")
        assert {(im["width"], im["height"]) for im in b["images"]} == {(256, 256)}
        ea = {(x["image_id"], x["object_id"]): x["ellipse"] for x in a["annotations"]}
        eb = {(x["image_id"], x["object_id"]): x["ellipse"] for x in b["annotations"]}
        common = sorted(set(ea) & set(eb))
        assert len(common) >= 0.8 * max(len(ea), len(eb))  # visibility is resampled at the new size; geometry is not
        np.testing.assert_allclose([eb[k] for k in common], _scaled(np.array([ea[k] for k in common]), 2.0), atol=1e-6)
    pa, pb = (json.loads((tmp_path / r / "scenes3d_2view/setting_00/poses.json").read_text()) for r in "ab")
    assert (pb["width"], pb["height"]) == (256, 256) and pb["K"][0][2] == 127.5
    assert pb["K"][0][0] == pytest.approx(2 * pa["K"][0][0])
    assert ((tmp_path / "a/scenes3d_2view/setting_00/gt.json").read_bytes()
            == (tmp_path / "b/scenes3d_2view/setting_00/gt.json").read_bytes())
    assert json.loads((tmp_path / "b/train/scenes.json").read_text())["width"] == 256
    import cv2

    assert cv2.imread(str(tmp_path / "b/train/images/000001.png")).shape == (256, 256, 3)
    # only the 3D sets: --only-3d, or --train-images 0 --test-images 0; same setting as with the 2D sets
    assert fs.main(["--out", str(tmp_path / "c"), *args, "--only-3d"]) == 0
    assert not (tmp_path / "c" / "train").exists() and not (tmp_path / "c" / "test").exists()
    assert ((tmp_path / "c/scenes3d_2view/setting_00/gt.json").read_bytes()
            == (tmp_path / "a/scenes3d_2view/setting_00/gt.json").read_bytes())
    assert ((tmp_path / "c/scenes3d_2view/setting_00/view_001.png").read_bytes()
            == (tmp_path / "a/scenes3d_2view/setting_00/view_001.png").read_bytes())


@pytest.mark.parametrize("arc", [40.0, 120.0])
def test_setting_views_spread_over_the_arc(arc):
    # the narrow-baseline 3D sets (--arc-3d 40): every pair of views within about 50 deg of each other
    # as seen from the cluster; the wide default spreads them over about 120 deg of azimuth
    widest = []
    for index in range(6):
        _, _, poses = fs._setting_scene(3, index, 10, fs.RenderOptions(), arc)
        d = np.stack([c2w[:3, 3] / np.linalg.norm(c2w[:3, 3]) for c2w in poses])
        widest.append(np.degrees(np.arccos(np.clip(d @ d.T, -1, 1))).max())
    if arc == 40.0:
        assert 30 < min(widest) and max(widest) < 55
    else:
        assert min(widest) > 100
