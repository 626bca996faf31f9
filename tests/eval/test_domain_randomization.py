"""Domain-randomised fruit scenes: deterministic, different from the default, shadows, fruit-free real patches."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from eval import domain_randomization as dr
from eval import fruit_scenes as fs
from eval.render import Primitives, cast, shadowed
from quadric_slam.camera import Camera, look_at


def _tree_bytes(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture
def fake_real(tmp_path):
    """A real-photo folder: green photos with red squares at their annotated fruit boxes (val unreadable)."""
    root = tmp_path / "real"
    rng = np.random.default_rng(0)
    for name, (w, h) in (("acfr_apples", (120, 80)), ("pear640", (160, 160))):
        folder = root / name / "train"
        (folder / "images").mkdir(parents=True)
        images, anns = [], []
        for k in range(3):
            img = np.zeros((h, w, 3), np.uint8)
            img[..., 1] = 160
            for _ in range(4):
                bw, bh = (int(x) for x in rng.integers(8, 25, 2))
                x, y = int(rng.integers(0, w - bw)), int(rng.integers(0, h - bh))
                img[y : y + bh, x : x + bw] = (0, 0, 255)  # BGR red
                anns.append({"id": len(anns) + 1, "image_id": k + 1, "category_id": 1, "bbox": [x, y, bw, bh]})
            cv2.imwrite(str(folder / "images" / f"{k}.png"), img)
            images.append({"id": k + 1, "file_name": f"{k}.png", "width": w, "height": h})
        (folder / "annotations.json").write_text(json.dumps({"images": images, "annotations": anns, "categories": []}))
        val = root / name / "val"
        val.mkdir()
        (val / "annotations.json").write_text("not json: the val split must never be read")
    return root


def test_pick_free_patch_avoids_every_box():
    boxes = np.array([[0, 0, 60, 100], [60, 0, 40, 50]], float)  # free: x in [60, 100), y in [50, 100)
    for seed in range(50):
        found = dr.pick_free_patch(np.random.default_rng(seed), boxes, 100, 100, 10, 60, margin=1.0)
        assert found is not None
        x, y, side = found
        assert x >= 61 and y >= 51 and x + side <= 100 and y + side <= 100 and side >= 10
    full = np.array([[0, 0, 100, 100]], float)
    assert dr.pick_free_patch(np.random.default_rng(0), full, 100, 100, 10, 50) is None
    assert dr.pick_free_patch(np.random.default_rng(0), np.zeros((0, 4)), 40, 30, 10, 50) is not None


def test_real_patches_are_fruit_free(fake_real):
    bank = dr.RealPatchBank(fake_real)
    assert len(bank.sets) == 2
    for seed in range(30):
        patch = bank.sample(np.random.default_rng(seed), 64, 64)
        assert patch is not None and patch.shape == (64, 64, 3)
        assert patch[..., 0].max() < 0.05 and patch[..., 1].min() > 0.55  # no red fruit pixel, all green photo


def test_missing_real_folder_falls_back_to_procedural(tmp_path):
    look, _ = dr.sample_look(np.random.default_rng(0), ["apple"], "overcast", str(tmp_path / "nowhere"))
    with pytest.warns(UserWarning, match="fall back to procedural"):
        imgs = [dr.background(np.random.default_rng(s), look, 32, 32, 0.25) for s in range(6)]
    assert all(im.shape == (32, 32, 3) and np.isfinite(im).all() for im in imgs)


def test_shadow_rays_find_the_occluder():
    prims = Primitives(np.array([[0.0, 0.0, 0.2]]), np.full((1, 3), 0.05), np.eye(3)[None],
                       leaf_centers=np.array([[0.3, 0.0, 0.2]]), leaf_e1=np.array([[1.0, 0, 0]]),
                       leaf_e2=np.array([[0, 1.0, 0]]),
                       leaf_half_length=np.array([0.05]), leaf_half_width=np.array([0.03]),
                       capsule_p0=np.array([[-0.5, 0.3, 0.3]]), capsule_p1=np.array([[0.5, 0.3, 0.3]]),
                       capsule_radius=np.array([0.02]))
    pts = np.array([[0, 0, 0], [0.2, 0, 0], [0, 0, 0.4], [0.3, 0.01, 0], [0.0, 0.3, 0.0], [0.0, 0.3, 0.5]])
    np.testing.assert_array_equal(shadowed(pts, [0, 0, 1], prims), [True, False, False, True, True, False])
    # a point's own primitive never shadows it
    own = shadowed(np.array([[0.0, 0.0, 0.15]]), [0, 0, 1], prims, np.array([1]), np.array([0]))
    assert not own[0]


def _lone_fruit(leaf_above: bool):
    rng = np.random.default_rng(0)
    cluster = fs.sample_cluster(rng, 6, 6)
    n = 1
    leaf = dict(leaf_centers=np.array([[0.0, 0.0, 0.3]]), leaf_e1=np.array([[1.0, 0, 0]]),
                leaf_e2=np.array([[0, 1.0, 0]]),
                leaf_half_length=np.array([0.2]), leaf_half_width=np.array([0.1])) if leaf_above else {}
    prims = Primitives(np.zeros((1, 3)), np.array([[0.05, 0.048, 0.046]]), np.eye(3)[None], **leaf)
    import dataclasses

    look, colors = dr.sample_look(np.random.default_rng(1), ["apple"], "sun")
    look.sun = np.array([0.0, 0.0, 1.0])
    return dataclasses.replace(cluster, prims=prims, kinds=["apple"] * n, light=look.sun, fruit_colors=colors,
                               fruit_pattern=cluster.fruit_pattern[:n], leaf_colors=np.full((1, 3), 0.3), dr=look)


def test_shadow_darkens_a_fruit_hidden_from_the_sun(monkeypatch):
    monkeypatch.setattr(dr, "background", lambda rng, look, h, w, scale: np.zeros((h, w, 3), np.float32))
    cam = Camera(fs.intrinsics(200.0), 128, 128, look_at([0, -0.6, 0], [0, 0, 0], [0, 0, 1]))
    out = []
    for leaf in (False, True):
        cluster = _lone_fruit(leaf)
        hits = cast(cam, cluster.prims)
        assert not np.any(hits.kind == 2)  # the leaf is out of view: only its shadow can change the fruit
        out.append((dr.shade_scene(cluster, hits, np.random.default_rng(2)), hits))
    (lit, hits), (dark, _) = out
    top = (hits.kind == 1) & (hits.normal[..., 2] > 0.5)  # fruit pixels facing the sun
    assert top.sum() > 50
    assert dark[top].mean() < 0.75 * lit[top].mean()
    bottom = (hits.kind == 1) & (hits.normal[..., 2] < -0.5)  # away from the sun: ambient only either way
    np.testing.assert_allclose(dark[bottom].mean(), lit[bottom].mean(), rtol=0.05)


def test_domain_randomized_set_is_deterministic_and_keeps_the_geometry(tmp_path, fake_real):
    args = ["--train-images", "4", "--views-per-scene", "2", "--test-images", "0", "--scenes-3d", "1",
            "--views-3d", "2", "--views-3d-10", "0", "--seed", "4"]
    dr_args = [*args, "--domain-randomize", "--real-root", str(fake_real)]
    assert fs.main(["--out", str(tmp_path / "a"), *dr_args]) == 0
    assert fs.main(["--out", str(tmp_path / "b"), *dr_args]) == 0
    assert fs.main(["--out", str(tmp_path / "c"), *args]) == 0
    a, b, c = (_tree_bytes(tmp_path / r) for r in "abc")
    assert a == b
    assert a.keys() == c.keys()
    assert all(a[k] != c[k] for k in a if k.endswith(".png"))
    # same fruit and cameras as the default set; only the look and the extra leaves differ
    sa, sc = (json.loads((tmp_path / r / "train/scenes.json").read_text()) for r in "ac")
    assert sa["scenes"][0]["ellipsoids"] == sc["scenes"][0]["ellipsoids"]
    assert ([v["camera_to_world"] for v in sa["scenes"][0]["views"]]
            == [v["camera_to_world"] for v in sc["scenes"][0]["views"]])
    assert a["scenes3d_2view/setting_00/gt.json"] == c["scenes3d_2view/setting_00/gt.json"]


def test_domain_randomized_fruit_are_less_visible(tmp_path, fake_real):
    vis = []
    for on in (False, True):
        opts = fs.RenderOptions(64, on, str(fake_real))
        coco = fs.generate_2d_split(tmp_path / str(on), "train", 24, 7, 4, 1, opts)
        vis.append(np.mean([x["visibility"] for x in coco["annotations"]]))
    assert vis[1] < vis[0] - 0.05, vis


def test_randomized_cluster_adds_leaves_in_front():
    rng = np.random.default_rng(3)
    cluster = fs.sample_cluster(rng, 8, 12)
    _, poses = fs.sample_cameras(rng, cluster, 3)
    out = dr.randomize_cluster(cluster, poses, np.random.default_rng(9))
    p0, p1 = cluster.prims, out.prims
    m0, m1 = len(p0.leaf_centers), len(p1.leaf_centers)
    assert m1 - m0 >= dr.EXTRA_LEAVES[0] and len(out.leaf_colors) == m1
    np.testing.assert_array_equal(p1.leaf_centers[:m0], p0.leaf_centers)
    np.testing.assert_array_equal(p1.centers, p0.centers)
    # every new leaf is clear of the fruit's bounding spheres
    d = np.linalg.norm(p1.leaf_centers[m0:, None] - p1.centers[None], axis=-1)
    assert np.all(d > p1.radii.max(1)[None] + 0.01 - 1e-12)
    # some new leaves lie toward a camera, in front of the cluster
    eyes = np.array([c[:3, 3] for c in poses])
    toward = (p1.leaf_centers[m0:] @ (eyes / np.linalg.norm(eyes, axis=1, keepdims=True)).T).max(axis=1)
    assert np.sum(toward > 0.5 * cluster.radius) >= dr.FRONT_LEAVES[0] // 2
    assert out.dr.mode in dr.LIGHT_MODES and out.fruit_colors.shape == (len(p1.centers), 2, 3)
