"""Tests for quadric_slam.scene_io: round trips, nerfstudio equivalence, atomic writes, every validation error."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from quadric_slam.camera import Camera, look_at
from quadric_slam.ellipsoid import Ellipsoid
from quadric_slam.errors import InputError
from quadric_slam.scene_io import (
    Detection,
    EllipsoidRecord,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    check_detections_match_poses,
    check_ellipsoid_references,
    image_path,
    load_detections,
    load_ellipsoids,
    load_gt,
    load_poses,
    normalize_image_name,
    save_detections,
    save_ellipsoids,
    save_nerfstudio_transforms,
    save_poses,
)

K = np.array([[500.0, 0.0, 63.5], [0.0, 510.0, 60.0], [0.0, 0.0, 1.0]])


def make_cameras(n=3, per_view_k=False):
    cams = {}
    for i in range(n):
        angle = 2 * np.pi * i / n
        eye = [3 * np.cos(angle), 3 * np.sin(angle), 1.0 + 0.1 * i]
        k = K.copy()
        if per_view_k:
            k[0, 0] += 10 * i
        cams[f"view_{i:03d}.png"] = Camera(k, 128, 120 + (4 * i if per_view_k else 0), look_at(eye, [0.1, 0.0, 0.2]))
    return cams


def touch_images(folder: Path, names):
    for n in names:
        p = folder / n
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"\x89PNG")


def write(path: Path, obj) -> Path:
    path.write_text(json.dumps(obj) if not isinstance(obj, str) else obj)
    return path


def assert_cameras_equal(a, b, atol=1e-9):
    assert list(a) == list(b)
    for name in a:
        np.testing.assert_allclose(a[name].K, b[name].K, atol=atol)
        np.testing.assert_allclose(a[name].camera_to_world, b[name].camera_to_world, atol=atol)
        assert (a[name].width, a[name].height) == (b[name].width, b[name].height)


def native_poses():
    return {
        "K": K.tolist(), "width": 128, "height": 120,
        "views": [{"image": n, "camera_to_world": c.camera_to_world.tolist()} for n, c in make_cameras().items()],
    }


def raises_input_error(path, *, entry=None, field=None, contains=None, views_dir=None, loader=load_poses):
    with pytest.raises(InputError) as info:
        loader(path, views_dir) if loader is load_poses else loader(path)
    err = info.value
    msg = str(err)
    assert str(path) in msg and err.file == str(path)
    if entry is not None:
        assert err.entry == entry and entry in msg
    if field is not None:
        assert err.field == field and field in msg
    if contains is not None:
        assert contains in msg, msg
    return err


# ----------------------------------------------------------------------------- poses: round trips


@pytest.mark.parametrize("per_view_k", [False, True])
def test_native_poses_round_trip(tmp_path, per_view_k):
    cams = make_cameras(per_view_k=per_view_k)
    save_poses(tmp_path / "poses.json", cams)
    data = json.loads((tmp_path / "poses.json").read_text())
    assert ("K" in data) == (not per_view_k) and ("K" in data["views"][0]) == per_view_k
    touch_images(tmp_path, cams)
    assert_cameras_equal(load_poses(tmp_path / "poses.json", tmp_path), cams)
    assert_cameras_equal(load_poses(tmp_path / "poses.json"), cams)


def test_native_view_intrinsics_win(tmp_path):
    data = native_poses()
    own = (K * [[2, 1, 1], [1, 2, 1], [1, 1, 1]]).tolist()
    data["views"][1].update(K=own, width=64, height=48)
    cams = load_poses(write(tmp_path / "poses.json", data))
    np.testing.assert_allclose(cams["view_001.png"].K, own)
    assert (cams["view_001.png"].width, cams["view_001.png"].height) == (64, 48)
    np.testing.assert_allclose(cams["view_000.png"].K, K)
    assert cams["view_000.png"].width == 128


def test_nerfstudio_and_native_project_identically(tmp_path):
    cams = make_cameras(per_view_k=True)
    touch_images(tmp_path, cams)
    save_poses(tmp_path / "poses.json", cams)
    save_nerfstudio_transforms(tmp_path / "transforms.json", cams)
    native = load_poses(tmp_path / "poses.json", tmp_path)
    ns = load_poses(tmp_path / "transforms.json", tmp_path)
    assert_cameras_equal(native, ns)
    pts = np.random.default_rng(0).uniform(-0.5, 0.5, (20, 3))
    for name in cams:
        np.testing.assert_allclose(native[name].project(pts), ns[name].project(pts), atol=1e-9)
        np.testing.assert_allclose(native[name].project(pts), cams[name].project(pts), atol=1e-9)


def test_nerfstudio_hand_written_conventions(tmp_path):
    """A transforms.json as nerfstudio writes it: OpenGL axes, centres at i + 0.5, paths relative to its folder."""
    scene = tmp_path / "scene"
    touch_images(scene / "images", ["frame_00001.png", "frame_00002.jpg"])
    gl = np.eye(4)
    gl[:3, 3] = [0.0, 0.0, 5.0]  # OpenGL camera at z = 5 looking down -z at the origin
    data = {
        "camera_model": "OPENCV", "fl_x": 400.0, "fl_y": 400.0, "cx": 64.0, "cy": 48.0, "w": 128, "h": 96,
        "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
        "frames": [
            {"file_path": "./images/frame_00001.png", "transform_matrix": gl.tolist()},
            {"file_path": "images/frame_00002", "transform_matrix": gl[:3].tolist(), "fl_x": 200.0, "w": 256},
        ],
    }
    write(scene / "transforms.json", data)
    # views folder = scene/images: names relative to it; the extensionless path finds the .jpg
    cams = load_poses(scene / "transforms.json", scene / "images")
    assert list(cams) == ["frame_00001.png", "frame_00002.jpg"]
    c0, c1 = cams.values()
    np.testing.assert_allclose(c0.project(np.zeros(3)), [63.5, 47.5], atol=1e-12)  # cx - 0.5, cy - 0.5
    np.testing.assert_allclose(c0.project(np.array([0.0, 0.1, 0.0]))[1], 47.5 - 400 * 0.1 / 5)  # world +y is up
    assert (c1.width, c1.height) == (256, 96) and c1.K[0, 0] == 200.0 and c1.K[1, 1] == 400.0
    np.testing.assert_allclose(c1.camera_to_world, c0.camera_to_world)  # the 3x4 form
    # views folder = scene: names keep the images/ prefix; without a views folder the path is kept as written
    assert list(load_poses(scene / "transforms.json", scene)) == ["images/frame_00001.png", "images/frame_00002.jpg"]
    assert list(load_poses(scene / "transforms.json")) == ["images/frame_00001.png", "images/frame_00002"]


def test_nerfstudio_camera_angle(tmp_path):
    gl = np.eye(4)
    data = {"camera_angle_x": 2 * np.arctan(0.5), "w": 100, "h": 80,
            "frames": [{"file_path": "a.png", "transform_matrix": gl.tolist()}]}
    cam = load_poses(write(tmp_path / "transforms.json", data))["a.png"]
    np.testing.assert_allclose(cam.K, [[100.0, 0, 49.5], [0, 100.0, 39.5], [0, 0, 1]], atol=1e-12)


def test_rotation_reorthonormalised_on_read(tmp_path):
    data = native_poses()
    c2w = np.array(data["views"][0]["camera_to_world"])
    c2w[:3, :3] *= 1 + 2e-5
    data["views"][0]["camera_to_world"] = c2w.tolist()
    r = load_poses(write(tmp_path / "poses.json", data))["view_000.png"].camera_to_world[:3, :3]
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-14)
    np.testing.assert_allclose(r, c2w[:3, :3] / (1 + 2e-5), atol=1e-12)


# ----------------------------------------------------------------------------- poses: validation


def test_poses_invalid_json_and_top_level(tmp_path):
    raises_input_error(write(tmp_path / "poses.json", '{"views": [}'), contains="invalid JSON")
    raises_input_error(write(tmp_path / "poses.json", "[1, 2]"), contains="JSON object")
    raises_input_error(tmp_path / "missing.json", contains="no such file")
    raises_input_error(write(tmp_path / "poses.json", {"K": K.tolist()}), field="views", contains="missing")
    raises_input_error(write(tmp_path / "poses.json", {"views": []}), field="views")


POSE_CASES = [
    # (mutation of native_poses(), entry, field, words in the message)
    (lambda d: d["views"][2].pop("camera_to_world"), "views[2]", "camera_to_world", "missing"),
    (lambda d: d["views"][1].pop("image"), "views[1]", "image", "missing"),
    (lambda d: d["views"][2].__setitem__("camera_to_world", [[1, 0, 0], [0, 1, 0], [0, 0, 1]]),
     "views[2]", "camera_to_world", "shape"),
    (lambda d: d["views"][0]["camera_to_world"][0].__setitem__(3, float("nan")),
     "views[0]", "camera_to_world", "finite"),
    (lambda d: d["views"][0]["camera_to_world"][1].__setitem__(1, "x"), "views[0]", "camera_to_world", "numbers"),
    (lambda d: d["views"][2]["camera_to_world"][0].__setitem__(0, 1.5),
     "views[2]", "camera_to_world", "not a rotation"),
    (lambda d: d["views"][1].__setitem__("camera_to_world", np.diag([1.0, 1.0, -1.0, 1.0]).tolist()),
     "views[1]", "camera_to_world", "reflection"),
    (lambda d: d["views"][1]["camera_to_world"].__setitem__(3, [0, 0, 0.5, 1]),
     "views[1]", "camera_to_world", "last row"),
    (lambda d: d["views"][1].__setitem__("image", "/abs/view.png"), "views[1]", "image", "absolute"),
    (lambda d: d["views"][1].__setitem__("image", "../view.png"), "views[1]", "image", "leaves the views folder"),
    (lambda d: d["views"][1].__setitem__("image", "sub/../../view.png"),
     "views[1]", "image", "leaves the views folder"),
    (lambda d: d["views"][2].__setitem__("image", "./view_000.png"), "views[2]", "image", "listed twice"),
    (lambda d: d["views"][1].__setitem__("width", 0), "views[1]", "width", "positive"),
    (lambda d: d["views"][1].__setitem__("height", -4), "views[1]", "height", "positive"),
    (lambda d: d["views"][1].__setitem__("height", 12.5), "views[1]", "height", "whole number"),
    (lambda d: d.__setitem__("width", True), None, "width", "number"),
    (lambda d: d["views"][0].__setitem__("K", [[0.0, 0, 1], [0, 5, 1], [0, 0, 1]]), "views[0]", "K", "positive"),
    (lambda d: d.__setitem__("K", [[5.0, 0, 1], [0, -5, 1], [0, 0, 1]]), None, "K", "positive"),
    (lambda d: d.__setitem__("K", [[5.0, 0, 1], [0, 5, 1], [0, 1, 1]]), None, "K", "[0, 0, 1]"),
    (lambda d: d.pop("K"), "views[0]", "K", "missing"),
]


@pytest.mark.parametrize("mutate,entry,field,words", POSE_CASES)
def test_poses_validation_names_file_entry_field(tmp_path, mutate, entry, field, words):
    data = native_poses()
    mutate(data)
    raises_input_error(write(tmp_path / "poses.json", data), entry=entry, field=field, contains=words)


def test_poses_missing_image_file(tmp_path):
    path = write(tmp_path / "poses.json", native_poses())
    touch_images(tmp_path, ["view_000.png", "view_002.png"])
    raises_input_error(path, entry="views[1]", field="image", contains="view_001.png", views_dir=tmp_path)
    with pytest.raises(InputError) as info:  # the error names the missing folder
        load_poses(path, tmp_path / "nope")
    assert info.value.file == str(tmp_path / "nope") and "views folder does not exist" in str(info.value)


NS_CASES = [
    (lambda d: d["frames"][1].pop("transform_matrix"), "frames[1]", "transform_matrix", "missing"),
    (lambda d: d["frames"][1]["transform_matrix"][0].__setitem__(1, 0.3),
     "frames[1]", "transform_matrix", "not a rotation"),
    (lambda d: d["frames"][0].pop("file_path"), "frames[0]", "file_path", "missing"),
    (lambda d: d["frames"][0].__setitem__("file_path", "../x.png"), "frames[0]", "file_path", "leaves"),
    (lambda d: d["frames"][1].__setitem__("file_path", "./view_000.png"), "frames[1]", "file_path", "twice"),
    (lambda d: d.__setitem__("fl_x", -1.0), None, "fl_x", "positive"),
    (lambda d: d["frames"][1].__setitem__("fl_y", 0), "frames[1]", "fl_y", "positive"),
    (lambda d: d["frames"][2].__setitem__("w", 0), "frames[2]", "w", "positive"),
    (lambda d: d.pop("h"), "frames[0]", "h", "missing"),
    (lambda d: d.pop("fl_x"), "frames[0]", "fl_x", "missing"),
    (lambda d: d.__setitem__("k4", 0.01), None, "k4", "fisheye"),
    (lambda d: d.__setitem__("k1", "big"), None, "k1", "number"),
    (lambda d: d.__setitem__("camera_model", "OPENCV_FISHEYE"), None, "camera_model", "pinhole"),
    (lambda d: d.update(camera_angle_x=4.0) or d.pop("fl_x"), None, "camera_angle_x", "(0, pi)"),
    (lambda d: d.__setitem__("frames", {}), None, "frames", "array"),
]


@pytest.mark.parametrize("mutate,entry,field,words", NS_CASES)
def test_nerfstudio_validation_names_file_entry_field(tmp_path, mutate, entry, field, words):
    save_nerfstudio_transforms(tmp_path / "transforms.json", make_cameras())
    data = json.loads((tmp_path / "transforms.json").read_text())
    mutate(data)
    raises_input_error(write(tmp_path / "transforms.json", data), entry=entry, field=field, contains=words)


def test_nerfstudio_distortion_is_kept_for_undistortion(tmp_path):
    save_nerfstudio_transforms(tmp_path / "transforms.json", make_cameras())
    data = json.loads((tmp_path / "transforms.json").read_text())
    data.update(camera_model="OPENCV", k1=-0.1, k2=0.02, p1=0.001)
    data["frames"][1]["k3"] = 0.003
    cams = list(load_poses(write(tmp_path / "transforms.json", data)).values())
    np.testing.assert_allclose(cams[0].distortion, [-0.1, 0.02, 0.001, 0.0, 0.0])
    np.testing.assert_allclose(cams[1].distortion, [-0.1, 0.02, 0.001, 0.0, 0.003])
    data.update(k1=0.0, k2=0.0, p1=0.0)
    data["frames"][1]["k3"] = 0.0
    assert all(c.distortion is None for c in load_poses(write(tmp_path / "transforms.json", data)).values())


def test_nerfstudio_missing_image_file(tmp_path):
    save_nerfstudio_transforms(tmp_path / "transforms.json", make_cameras())
    touch_images(tmp_path, ["view_000.png", "view_001.png"])
    raises_input_error(tmp_path / "transforms.json", entry="frames[2]", field="file_path", contains="no image",
                       views_dir=tmp_path)


def test_normalize_image_name():
    assert normalize_image_name("./a/./b.png", "f", "e") == "a/b.png"
    assert normalize_image_name("a\\b.png", "f", "e") == "a/b.png"
    assert normalize_image_name("a/../b.png", "f", "e") == "b.png"
    for bad in ["", "  ", 3, None, "/x.png", "C:/x.png", "..", "a/../../b.png", "."]:
        with pytest.raises(InputError) as info:
            normalize_image_name(bad, "f.json", "views[0]")
        assert str(info.value).startswith("f.json: views[0].image: ")
    assert image_path("/data/views", "a/b.png") == Path("/data/views/a/b.png")


# ----------------------------------------------------------------------------- detections


def sample_detections():
    return {
        "view_000.png": [
            Detection(np.array([10.0, 20.0, 8.0, 4.0, 0.3]), score=0.9, visible_box=np.array([2.0, 16.0, 18.0, 24.0]),
                      sigma=np.array([1.0, 1.0, 0.5, 0.4, 0.05]), object_id=3),
            Detection(np.array([50.0, 60.0, 9.0, 9.0, 0.0])),
        ],
        "view_001.png": [],
        "view_002.png": [Detection(np.array([1.0, 2.0, 3.0, 2.0, -1.0]), score=1.0)],
    }


def test_detections_round_trip(tmp_path):
    dets = sample_detections()
    save_detections(tmp_path / "detections.json", dets)
    raw = json.loads((tmp_path / "detections.json").read_text())
    assert set(raw["views"][0]["detections"][1]) == {"ellipse"}  # optional fields left out when unset
    back = load_detections(tmp_path / "detections.json")
    assert list(back) == list(dets)
    for name in dets:
        assert len(back[name]) == len(dets[name])
        for a, b in zip(back[name], dets[name]):
            np.testing.assert_allclose(a.ellipse, b.ellipse)
            assert a.score == b.score and a.object_id == b.object_id
            for fa, fb in ((a.visible_box, b.visible_box), (a.sigma, b.sigma)):
                assert (fa is None) == (fb is None)
                if fa is not None:
                    np.testing.assert_allclose(fa, fb)
    check_detections_match_poses(back, make_cameras())


def test_detections_normalised_with_sigma(tmp_path):
    data = {"views": [{"image": "./a.png", "detections": [
        {"ellipse": [0, 0, 2.0, 5.0, 0.2], "sigma": [1, 2, 0.2, 0.5, 0.1], "score": None}]}]}
    d = load_detections(write(tmp_path / "detections.json", data))["a.png"][0]
    np.testing.assert_allclose(d.ellipse, [0, 0, 5.0, 2.0, 0.2 + np.pi / 2 - np.pi])
    np.testing.assert_allclose(d.sigma, [1, 2, 0.5, 0.2, 0.1])
    assert d.score is None


def base_detections():
    return {"views": [
        {"image": "view_000.png", "detections": [{"ellipse": [1, 2, 3, 2, 0.1], "score": 0.5}]},
        {"image": "view_001.png", "detections": [
            {"ellipse": [1, 2, 3, 2, 0.1]},
            {"ellipse": [4, 5, 6, 2, 0.1], "score": 0.7, "visible_box": [0, 0, 4, 4], "sigma": [1, 1, 1, 1, 0.1],
             "object_id": 2}]},
    ]}


DET_CASES = [
    (lambda d: d.pop("views"), None, "views", "missing"),
    (lambda d: d["views"][1].pop("detections"), "views[1]", "detections", "missing"),
    (lambda d: d["views"][1]["detections"][1].pop("ellipse"), "views[1].detections[1]", "ellipse", "missing"),
    (lambda d: d["views"][1]["detections"][1].__setitem__("ellipse", [1, 2, 3]),
     "views[1].detections[1]", "ellipse", "shape"),
    (lambda d: d["views"][1]["detections"][1]["ellipse"].__setitem__(3, 0.0),
     "views[1].detections[1]", "ellipse", "positive"),
    (lambda d: d["views"][1]["detections"][0]["ellipse"].__setitem__(2, -3.0),
     "views[1].detections[0]", "ellipse", "positive"),
    (lambda d: d["views"][1]["detections"][0]["ellipse"].__setitem__(0, float("inf")),
     "views[1].detections[0]", "ellipse", "finite"),
    (lambda d: d["views"][0]["detections"][0].__setitem__("score", 1.5), "views[0].detections[0]", "score", "[0, 1]"),
    (lambda d: d["views"][0]["detections"][0].__setitem__("score", -0.1), "views[0].detections[0]", "score", "[0, 1]"),
    (lambda d: d["views"][1]["detections"][1].__setitem__("sigma", [1, 1, 0, 1, 0.1]),
     "views[1].detections[1]", "sigma", "positive"),
    (lambda d: d["views"][1]["detections"][1].__setitem__("sigma", [1, 1, 1]),
     "views[1].detections[1]", "sigma", "shape"),
    (lambda d: d["views"][1]["detections"][1].__setitem__("visible_box", [5, 0, 4, 4]),
     "views[1].detections[1]", "visible_box", "x0 <= x1"),
    (lambda d: d["views"][1]["detections"][1].__setitem__("object_id", 1.5),
     "views[1].detections[1]", "object_id", "integer"),
    (lambda d: d["views"][1].__setitem__("image", "../x.png"), "views[1]", "image", "leaves"),
    (lambda d: d["views"][1].__setitem__("image", "view_000.png"), "views[1]", "image", "twice"),
]


@pytest.mark.parametrize("mutate,entry,field,words", DET_CASES)
def test_detections_validation_names_file_entry_field(tmp_path, mutate, entry, field, words):
    data = base_detections()
    mutate(data)
    raises_input_error(write(tmp_path / "detections.json", data), entry=entry, field=field, contains=words,
                       loader=load_detections)


def test_detection_naming_unknown_image(tmp_path):
    dets = load_detections(write(tmp_path / "detections.json", {"views": [
        {"image": "view_000.png", "detections": []}, {"image": "other.png", "detections": []}]}))
    with pytest.raises(InputError) as info:
        check_detections_match_poses(dets, make_cameras(), str(tmp_path / "detections.json"))
    err = info.value
    assert (err.entry, err.field) == ("views[1]", "image")
    assert str(tmp_path / "detections.json") in str(err) and "other.png" in str(err) and "views[1].image" in str(err)


# ----------------------------------------------------------------------------- ellipsoids


def sample_records(extras=True):
    rot = Rotation.from_rotvec([0.1, 0.2, -0.3]).as_matrix()
    cov = np.diag(np.arange(1.0, 10.0)) * 1e-4
    recs = [EllipsoidRecord(0, Ellipsoid([0.1, 0.2, 0.3], [0.05, 0.04, 0.03], rot)),
            EllipsoidRecord(7, Ellipsoid([1.0, -1.0, 0.5], [0.2, 0.2, 0.1], np.eye(3)))]
    if extras:
        recs[0].views = ["view_000.png", "view_002.png"]
        recs[0].detections = [("view_000.png", 0), ("view_002.png", 0)]
        recs[0].reprojection_rms_px = 0.8
        recs[0].covariance = cov
    return recs


@pytest.mark.parametrize("extras", [False, True])
def test_ellipsoids_round_trip(tmp_path, extras):
    recs = sample_records(extras)
    save_ellipsoids(tmp_path / "ellipsoids.json", recs)
    raw = json.loads((tmp_path / "ellipsoids.json").read_text())
    assert raw["units"] == "m"
    assert ("covariance" in raw["ellipsoids"][0]) == extras and "views" not in raw["ellipsoids"][1]
    back = load_ellipsoids(tmp_path / "ellipsoids.json")
    assert [r.id for r in back] == [0, 7]
    for a, b in zip(back, recs):
        for attr in ("center", "radii", "rotation"):
            np.testing.assert_allclose(getattr(a.ellipsoid, attr), getattr(b.ellipsoid, attr), atol=1e-12)
        assert a.views == b.views and a.detections == b.detections and a.reprojection_rms_px == b.reprojection_rms_px
        assert (a.covariance is None) == (b.covariance is None)
    if extras:
        np.testing.assert_allclose(back[0].covariance, recs[0].covariance)
        check_ellipsoid_references(back, sample_detections())
        with pytest.raises(InputError) as info:
            check_ellipsoid_references(back, {"view_000.png": [], "view_002.png": []})
        assert "ellipsoids[0].detections[0]" in str(info.value)
    assert len(load_gt(tmp_path / "ellipsoids.json")) == 2


def base_ellipsoids():
    save = {"units": "m", "ellipsoids": [
        {"id": 0, "center": [0, 0, 1], "radii": [0.1, 0.2, 0.3], "rotation": np.eye(3).tolist()},
        {"id": 1, "center": [0, 1, 1], "radii": [0.1, 0.2, 0.3], "rotation": np.eye(3).tolist(),
         "views": ["a.png"], "detections": [["a.png", 0]], "reprojection_rms_px": 1.0,
         "covariance": (np.eye(9) * 1e-3).tolist()}]}
    return save


def _asym(d):
    c = np.eye(9)
    c[0, 1] = 0.5
    d["ellipsoids"][1]["covariance"] = c.tolist()


ELL_CASES = [
    (lambda d: d.__setitem__("units", "mm"), None, "units", '"m"'),
    (lambda d: d.pop("ellipsoids"), None, "ellipsoids", "missing"),
    (lambda d: d["ellipsoids"][1].pop("radii"), "ellipsoids[1]", "radii", "missing"),
    (lambda d: d["ellipsoids"][1].__setitem__("radii", [0.1, 0.0, 0.3]), "ellipsoids[1]", "radii", "positive"),
    (lambda d: d["ellipsoids"][0].__setitem__("radii", [0.1, -0.2, 0.3]), "ellipsoids[0]", "radii", "positive"),
    (lambda d: d["ellipsoids"][0].__setitem__("center", [0, 0]), "ellipsoids[0]", "center", "shape"),
    (lambda d: d["ellipsoids"][0]["center"].__setitem__(0, float("nan")), "ellipsoids[0]", "center", "finite"),
    (lambda d: d["ellipsoids"][1]["rotation"][0].__setitem__(0, 2.0), "ellipsoids[1]", "rotation", "not a rotation"),
    (lambda d: d["ellipsoids"][1].__setitem__("rotation", (-np.eye(3)).tolist()),
     "ellipsoids[1]", "rotation", "reflection"),
    (lambda d: d["ellipsoids"][1].__setitem__("id", 0), "ellipsoids[1]", "id", "twice"),
    (lambda d: d["ellipsoids"][1].__setitem__("id", "one"), "ellipsoids[1]", "id", "integer"),
    (lambda d: d["ellipsoids"][1].__setitem__("views", "a.png"), "ellipsoids[1]", "views", "array"),
    (lambda d: d["ellipsoids"][1].__setitem__("views", ["../a.png"]), "ellipsoids[1]", "views[0]", "leaves"),
    (lambda d: d["ellipsoids"][1].__setitem__("detections", [["a.png"]]), "ellipsoids[1]", "detections[0]", "pair"),
    (lambda d: d["ellipsoids"][1].__setitem__("detections", [["a.png", -1]]),
     "ellipsoids[1]", "detections[0]", "non-negative"),
    (lambda d: d["ellipsoids"][1].__setitem__("reprojection_rms_px", -1.0),
     "ellipsoids[1]", "reprojection_rms_px", ">= 0"),
    (lambda d: d["ellipsoids"][1].__setitem__("covariance", np.eye(6).tolist()),
     "ellipsoids[1]", "covariance", "shape"),
    (_asym, "ellipsoids[1]", "covariance", "symmetric"),
    (lambda d: d["ellipsoids"][1].__setitem__("kind", 3), "ellipsoids[1]", "kind", "string"),
    (lambda d: d["ellipsoids"][1].__setitem__("covariance", (-np.eye(9)).tolist()),
     "ellipsoids[1]", "covariance", "semi-definite"),
]


@pytest.mark.parametrize("mutate,entry,field,words", ELL_CASES)
def test_ellipsoids_validation_names_file_entry_field(tmp_path, mutate, entry, field, words):
    data = base_ellipsoids()
    mutate(data)
    raises_input_error(write(tmp_path / "ellipsoids.json", data), entry=entry, field=field, contains=words,
                       loader=load_ellipsoids)


def test_gt_kind_is_read_with_the_rest(tmp_path):
    """gt.json is read once: the optional ``kind`` comes with each record (None where absent)."""
    data = base_ellipsoids()
    data["ellipsoids"][0]["kind"] = "apple"
    assert [r.kind for r in load_gt(write(tmp_path / "gt.json", data))] == ["apple", None]


def test_gt_without_units_is_metres(tmp_path):
    data = base_ellipsoids()
    data.pop("units")
    assert len(load_gt(write(tmp_path / "gt.json", data))) == 2


# ----------------------------------------------------------------------------- atomic writes


def test_atomic_writes(tmp_path):
    target = tmp_path / "sub" / "out.json"
    atomic_write_json(target, {"a": np.arange(3), "b": np.float32(1.5)})
    assert json.loads(target.read_text()) == {"a": [0, 1, 2], "b": 1.5}
    atomic_write_text(target, "hello")
    assert target.read_text() == "hello"
    atomic_write_bytes(tmp_path / "x.bin", b"\x00\x01")
    assert (tmp_path / "x.bin").read_bytes() == b"\x00\x01"
    umask = os.umask(0)
    os.umask(umask)
    assert (target.stat().st_mode & 0o777) == (0o666 & ~umask)
    # a failing write (NaN is not JSON) leaves the old file intact and no temporary behind
    with pytest.raises(ValueError):
        atomic_write_json(target, {"x": float("nan")})
    assert target.read_text() == "hello"

    with pytest.raises(TypeError):
        atomic_write_bytes(target, "not bytes")  # fails inside the write: the temp file is removed
    assert target.read_text() == "hello"
    assert sorted(p.name for p in (tmp_path / "sub").iterdir()) == ["out.json"]


def test_writers_are_atomic(tmp_path, monkeypatch):
    """An interrupted replace leaves the previous poses.json and no temporary file."""
    save_poses(tmp_path / "poses.json", make_cameras())
    before = (tmp_path / "poses.json").read_text()

    def fail(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError):
        save_poses(tmp_path / "poses.json", make_cameras(2))
    assert (tmp_path / "poses.json").read_text() == before
    assert [p.name for p in tmp_path.iterdir()] == ["poses.json"]
