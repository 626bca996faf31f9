"""COLMAP sparse models as poses: text and binary models of a rendered scene give its poses and the
same ellipsoids as its poses.json; lens distortion is undistorted; scale-free poses get a scale."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from fusion.localize import main
from quadric_slam.camera import Camera
from quadric_slam.colmap_io import colmap_intrinsics, find_model_dir, load_colmap_poses, save_colmap_text
from quadric_slam.errors import InputError
from quadric_slam.scene_io import load_poses, poses_are_scale_free
from eval.fusion_scenes import make_scene, write_scene

pycolmap = pytest.importorskip("pycolmap")


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    scene = make_scene(5, n_objects=6, n_views=3, width=320, height=240)
    d = write_scene(scene, tmp_path_factory.mktemp("scene"), images="blank")
    cams = load_poses(d / "poses.json", d)
    save_colmap_text(d / "sparse_txt", cams)
    rec = pycolmap.Reconstruction(str(d / "sparse_txt"))
    (d / "sparse_bin" / "0").mkdir(parents=True)
    rec.write_binary(str(d / "sparse_bin" / "0"))
    return d


def _assert_same_cameras(a: dict[str, Camera], b: dict[str, Camera]) -> None:
    assert set(a) == set(b)
    for n in a:
        np.testing.assert_allclose(a[n].K, b[n].K, atol=1e-9)
        np.testing.assert_allclose(a[n].camera_to_world, b[n].camera_to_world, atol=1e-9)
        assert (a[n].width, a[n].height) == (b[n].width, b[n].height)


def test_text_and_binary_models_give_the_poses(scene_dir):
    ref = load_poses(scene_dir / "poses.json", scene_dir)
    txt = load_poses(scene_dir / "sparse_txt", scene_dir)
    binary = load_poses(scene_dir / "sparse_bin", scene_dir)  # a folder holding one model, 0/
    _assert_same_cameras(ref, txt)
    _assert_same_cameras(ref, binary)
    assert list(txt) == sorted(txt)
    assert poses_are_scale_free(scene_dir / "sparse_txt") and not poses_are_scale_free(scene_dir / "poses.json")
    assert find_model_dir(scene_dir / "sparse_bin") == scene_dir / "sparse_bin" / "0"
    # a model file itself names its folder
    _assert_same_cameras(ref, load_poses(scene_dir / "sparse_txt" / "images.txt", scene_dir))


def _localize(scene_dir: Path, poses: Path, out: Path, *extra: str) -> dict:
    """Run localize on ``scene_dir``'s detections with ``poses``; the ellipsoids.json document."""
    args = ["--views", str(scene_dir), "--poses", str(poses), "--detections", str(scene_dir / "detections.json"),
            "--out", str(out), "--quiet", *extra]
    assert main(args) == 0
    return json.loads((out / "ellipsoids.json").read_text())


def _assert_same_ellipsoids(doc: dict, ref: dict, scale: float = 1.0, atol: float = 1e-6) -> None:
    """Every ellipsoid of ``ref`` (scaled by ``scale``) has one in ``doc`` with the same centre and radii."""
    assert len(doc["ellipsoids"]) == len(ref["ellipsoids"])
    centers = np.array([e["center"] for e in doc["ellipsoids"]])
    for r in ref["ellipsoids"]:
        k = int(np.argmin(np.linalg.norm(centers - scale * np.asarray(r["center"]), axis=1)))
        np.testing.assert_allclose(doc["ellipsoids"][k]["center"], scale * np.asarray(r["center"]), atol=atol)
        np.testing.assert_allclose(np.sort(doc["ellipsoids"][k]["radii"]), scale * np.sort(r["radii"]), atol=atol)


def test_colmap_models_give_the_same_ellipsoids(scene_dir, tmp_path, capsys):
    ref = _localize(scene_dir, scene_dir / "poses.json", tmp_path / "ref")
    assert ref["units"] == "m" and len(ref["ellipsoids"]) == 6
    d = tmp_path / "scene"
    shutil.copytree(scene_dir, d)
    # the same scene at 1/4 of its size, as a scale-free reconstruction would give it
    cams = load_poses(d / "poses.json", d)
    quarter = {}
    for n, c in cams.items():
        c2w = c.camera_to_world.copy()
        c2w[:3, 3] /= 4
        quarter[n] = Camera(c.K, c.width, c.height, c2w)
    save_colmap_text(d / "quarter", quarter)
    a, b = list(cams)[:2]
    dist = float(np.linalg.norm(cams[a].center - cams[b].center))
    for model in ("sparse_txt", "sparse_bin", "quarter"):
        doc = _localize(d, d / model, tmp_path / model, "--known-distance", a, b, repr(dist))
        assert doc["units"] == "m"
        _assert_same_ellipsoids(doc, ref)
    # without a scale: model units, said in the outputs and on stderr
    capsys.readouterr()
    raw = _localize(d, d / "quarter", tmp_path / "unscaled")
    assert "no metric scale" in capsys.readouterr().err
    assert raw["units"] == "model" and "model's units" in (tmp_path / "unscaled" / "report.md").read_text()
    _assert_same_ellipsoids(raw, ref, scale=0.25, atol=1e-5)
    # --fruit-diameter: the median fruit gets the diameter given, and the scene is metric again
    median = float(np.median([2 * np.mean(e["radii"]) for e in ref["ellipsoids"]]))
    doc = _localize(d, d / "quarter", tmp_path / "fruit", "--fruit-diameter", repr(median))
    assert doc["units"] == "m"
    _assert_same_ellipsoids(doc, ref, atol=1e-5)


@pytest.mark.parametrize("extra, field", [
    (["--known-distance", "nope.png", "view_001.png", "0.5"], "IMAGE_A"),
    (["--known-distance", "view_000.png", "view_001.png", "-1"], "METRES"),
    (["--known-distance", "view_000.png", "view_000.png", "1"], "coincide"),
])
def test_bad_known_distance_exit_2_and_writes_nothing(scene_dir, tmp_path, capsys, extra, field):
    out = tmp_path / "out"
    args = ["--views", str(scene_dir), "--poses", str(scene_dir / "sparse_txt"), "--detections",
            str(scene_dir / "detections.json"), "--out", str(out), "--quiet", *extra]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--known-distance" in err[0] and field in err[0]
    assert not out.exists()


def _write_model(folder: Path, cameras_txt: str, images_txt: str) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "cameras.txt").write_text(cameras_txt)
    (folder / "images.txt").write_text(images_txt)
    (folder / "points3D.txt").write_text("")
    return folder


def test_camera_models_and_pixel_convention(tmp_path):
    m = _write_model(tmp_path / "m",
                     "1 SIMPLE_RADIAL 640 480 500 320.5 240.5 -0.05\n2 SIMPLE_PINHOLE 640 480 400 320 240\n",
                     "1 1 0 0 0 0 0 0 1 a.png\n\n2 1 0 0 0 0 0 1 2 b.png\n\n")
    poses = load_colmap_poses(m)
    a, b = poses.cameras["a.png"], poses.cameras["b.png"]
    np.testing.assert_allclose(a.K, [[500, 0, 320], [0, 500, 240], [0, 0, 1]])  # centres at +0.5 in COLMAP
    np.testing.assert_allclose(a.distortion, [-0.05, 0, 0, 0])
    assert b.distortion is None
    np.testing.assert_allclose(b.camera_to_world[:3, 3], [0, 0, -1])  # t = -R c
    k, dist = colmap_intrinsics("OPENCV", np.array([500, 510, 320, 240, 0.1, -0.01, 0.001, 0.002]), "f", "camera 1")
    np.testing.assert_allclose(dist, [0.1, -0.01, 0.001, 0.002])
    assert k[1, 1] == 510


@pytest.mark.parametrize("cameras_txt, images_txt, expect", [
    ("1 OPENCV_FISHEYE 640 480 500 500 320 240 0 0 0 0\n", "1 1 0 0 0 0 0 0 1 a.png\n\n",
     "OPENCV_FISHEYE is not supported"),
    ("1 PINHOLE 640 480 -5 500 320 240\n", "1 1 0 0 0 0 0 0 1 a.png\n\n", "focal lengths must be positive"),
    ("1 PINHOLE 640 480 500 500 320 240\n", "1 1 0 0 0 0 0 0 1 missing.png\n\n", "no file 'missing.png'"),
    ("1 PINHOLE 640 480 500 500 320 240\n", "1 1 0 0 0 0 0 0 1 ../a.png\n\n", "leave"),
    ("1 PINHOLE 640 480 five 500 320 240\n", "", "cannot be read as a COLMAP model"),
])
def test_bad_models_raise_input_error(tmp_path, cameras_txt, images_txt, expect):
    views = tmp_path / "views"
    views.mkdir()
    (views / "a.png").write_bytes(b"")
    m = _write_model(tmp_path / "m", cameras_txt, images_txt)
    with pytest.raises(InputError, match=expect):
        load_poses(m, views)


def test_a_folder_that_is_no_model_is_refused(tmp_path):
    with pytest.raises(InputError, match="not a COLMAP sparse model"):
        load_poses(tmp_path, tmp_path)
