"""The ``localize`` command end to end on small synthetic scenes (fusion/localize.py, pipeline.py, report.py)."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from fusion.localize import main
from fusion.pipeline import localize_detections
from fusion.report import build_report, match_to_ground_truth, report_markdown
from quadric_slam.ellipsoid import Ellipsoid
from quadric_slam.errors3d import ellipsoid_errors
from quadric_slam.scene_io import Detection, check_ellipsoid_references, load_detections, load_ellipsoids
from eval.fusion_scenes import make_scene, write_scene


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    scene = make_scene(11, n_objects=8, n_views=3, width=320, height=240)
    return write_scene(scene, tmp_path_factory.mktemp("scene"), images="blank")


def _copy(scene_dir: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "scene"
    shutil.copytree(scene_dir, dst)
    return dst


def _args(d: Path, out: Path, *extra: str, detections: bool = True, gt: bool = True) -> list[str]:
    a = ["--views", str(d), "--poses", str(d / "poses.json"), "--out", str(out), "--quiet"]
    if detections:
        a += ["--detections", str(d / "detections.json")]
    if gt:
        a += ["--gt", str(d / "gt.json")]
    return a + list(extra)


def test_end_to_end_recovers_ellipsoids(scene_dir, tmp_path):
    out = tmp_path / "out"
    assert main(_args(scene_dir, out)) == 0
    for name in ("ellipsoids.json", "detections.json", "report.json", "report.md", "ellipsoids.ply", "recording.rrd"):
        assert (out / name).is_file(), name
    assert not [p for p in out.iterdir() if p.name.startswith(".")], "no temporary files left"
    records = load_ellipsoids(out / "ellipsoids.json")  # the project's own reader validates the output
    dets = load_detections(out / "detections.json")
    check_ellipsoid_references(records, dets)
    gt = load_ellipsoids(scene_dir / "gt.json")
    assert len(records) == len(gt)
    pairs = match_to_ground_truth([r.ellipsoid for r in records], [g.ellipsoid for g in gt])
    assert len(pairs) == len(gt)
    for i, j in pairs:
        err = ellipsoid_errors(records[i].ellipsoid, gt[j].ellipsoid)
        assert err["position_m"] < 1e-5 and err["size_frac"] < 1e-4
        assert err["rotation_rad"] is None or err["rotation_rad"] < 1e-3
        assert records[i].reprojection_rms_px < 1e-3
        assert records[i].covariance is not None and records[i].covariance.shape == (9, 9)
        assert len(records[i].views) == 3
    report = json.loads((out / "report.json").read_text())
    assert report["n_matched"] == len(gt) and report["misses"] == [] and report["false_objects"] == []
    assert report["mean"]["position_error_cm"] < 1e-3
    doc = json.loads((out / "ellipsoids.json").read_text())
    assert doc["unlocalized"] == []


def test_pipeline_with_object_ids_and_noise():
    scene = make_scene(12, n_objects=10, n_views=4, width=640, height=480, noise_px=0.5)
    dets = scene.detections(with_object_id=True)
    res = localize_detections(scene.cameras, dets)
    assert sorted(o.id for o in res.objects) == list(range(10))
    for o in res.objects:
        err = ellipsoid_errors(o.ellipsoid, scene.ellipsoids[o.id])
        assert err["position_m"] < 0.003 and err["size_frac"] < 0.1
        assert all(dets[n][k].object_id == o.id for n, k in o.detections)


def _edit_json(path: Path, fn) -> None:
    data = json.loads(path.read_text())
    fn(data)
    path.write_text(json.dumps(data))


def _bad_rotation(d):
    d["views"][1]["camera_to_world"][0][0] = 3.0


def _zero_axis(d):
    d["views"][0]["detections"][2]["ellipse"][2] = 0.0


def _unknown_image(d):
    d["views"][1]["image"] = "view_999.png"


def _missing_k(d):
    del d["K"]


@pytest.mark.parametrize("case,file,expect", [
    ("bad_rotation", "poses.json", ["poses.json", "views[1]", "camera_to_world"]),
    ("missing_k", "poses.json", ["poses.json", "K"]),
    ("zero_axis", "detections.json", ["detections.json", "views[0].detections[2]", "ellipse"]),
    ("nan_ellipse", "detections.json", ["detections.json", "views[0].detections[1]", "ellipse"]),
    ("unknown_image", "detections.json", ["detections.json", "views[1]", "image", "view_999.png"]),
    ("missing_image", "view_001.png", ["poses.json", "views[1]", "image"]),
    ("bad_gt", "gt.json", ["gt.json", "ellipsoids[0]", "radii"]),
    ("duplicate_object_id", "detections.json", ["detections.json", "views[0].detections[1]", "object_id"]),
])
def test_bad_input_exit_2_names_field_and_writes_nothing(scene_dir, tmp_path, capsys, case, file, expect):
    d = _copy(scene_dir, tmp_path)
    if case == "bad_rotation":
        _edit_json(d / file, _bad_rotation)
    elif case == "missing_k":
        _edit_json(d / file, _missing_k)
    elif case == "zero_axis":
        _edit_json(d / file, _zero_axis)
    elif case == "nan_ellipse":
        data = json.loads((d / file).read_text())
        data["views"][0]["detections"][1]["ellipse"][0] = "__NAN__"
        (d / file).write_text(json.dumps(data).replace('"__NAN__"', "NaN"))
    elif case == "unknown_image":
        _edit_json(d / file, _unknown_image)
    elif case == "missing_image":
        (d / file).unlink()
    elif case == "bad_gt":
        _edit_json(d / file, lambda g: g["ellipsoids"][0].__setitem__("radii", [0.01, -1.0, 0.01]))
    elif case == "duplicate_object_id":
        def dup(x):
            x["views"][0]["detections"][0]["object_id"] = 4
            x["views"][0]["detections"][1]["object_id"] = 4
        _edit_json(d / file, dup)
    out = tmp_path / "out"
    assert main(_args(d, out)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    for word in expect:
        assert word in err[0], (word, err[0])
    assert not out.exists(), "no output may be written for bad input"


def test_unreadable_image_is_bad_input(scene_dir, tmp_path, capsys):
    d = _copy(scene_dir, tmp_path)
    (d / "view_002.png").write_bytes(b"not a png")
    out = tmp_path / "out"
    assert main(_args(d, out)) == 2
    assert "view_002.png" in capsys.readouterr().err
    assert not out.exists()


def test_single_view_detections_warn_and_exit_0(scene_dir, tmp_path, capsys):
    d = _copy(scene_dir, tmp_path)
    _edit_json(d / "detections.json", lambda x: [v.__setitem__("detections", []) for v in x["views"][1:]])
    out = tmp_path / "out"
    assert main(_args(d, out)) == 0
    assert "warning" in capsys.readouterr().err
    doc = json.loads((out / "ellipsoids.json").read_text())
    assert doc["ellipsoids"] == []
    n_view0 = len(json.loads((d / "detections.json").read_text())["views"][0]["detections"])
    listed = [ref for u in doc["unlocalized"] for ref in u["detections"]]
    assert len(listed) == n_view0 and all(u["reason"] for u in doc["unlocalized"])
    report = json.loads((out / "report.json").read_text())
    assert report["n_matched"] == 0 and len(report["misses"]) == 8
    assert (out / "recording.rrd").is_file() and (out / "ellipsoids.ply").is_file()


def test_detector_options_with_given_detections_are_named_as_ignored(scene_dir, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(_args(scene_dir, out, "--flip-tta", "--scale", "0.5")) == 0
    err = capsys.readouterr().err
    assert "--scale, --flip-tta" in err and "ignored" in err
    assert (out / "ellipsoids.json").is_file()
    assert main(_args(scene_dir, tmp_path / "out2")) == 0
    assert "ignored" not in capsys.readouterr().err
    assert main(_args(scene_dir, tmp_path / "out3", "--no-flip-tta")) == 0
    assert "--no-flip-tta" in capsys.readouterr().err


@pytest.mark.parametrize("extra, flip", [((), True), (("--flip-tta",), True), (("--no-flip-tta",), False)])
def test_the_detector_runs_both_ways_round_unless_told_not_to(scene_dir, tmp_path, monkeypatch, extra, flip):
    import fusion.localize

    seen = {}

    def fake_detector(weights, images, progress, scale, fruit_px, score_thresh, flip):
        seen["flip"] = flip
        return {}

    monkeypatch.setattr(fusion.localize, "run_detector", fake_detector)
    assert main(_args(scene_dir, tmp_path / "out", *extra, detections=False)) == 0
    assert seen["flip"] is flip


def test_no_detections_at_all_is_not_an_error(scene_dir, tmp_path, capsys):
    d = _copy(scene_dir, tmp_path)
    _edit_json(d / "detections.json", lambda x: [v.__setitem__("detections", []) for v in x["views"]])
    out = tmp_path / "out"
    assert main(_args(d, out, gt=False)) == 0
    assert "no detections" in capsys.readouterr().err
    doc = json.loads((out / "ellipsoids.json").read_text())
    assert doc["ellipsoids"] == [] and doc["unlocalized"] == []
    assert not (out / "report.json").exists()


def test_min_views_leaves_two_view_objects_unlocalized(scene_dir, tmp_path):
    out = tmp_path / "out"
    assert main(_args(scene_dir, out, "--min-views", "4")) == 0
    doc = json.loads((out / "ellipsoids.json").read_text())
    assert doc["ellipsoids"] == []
    assert all("fewer than --min-views 4" in u["reason"] for u in doc["unlocalized"])
    assert main(_args(scene_dir, tmp_path / "o2", "--min-views", "1")) == 2


def test_unexplained_misses_flag_drops_or_keeps_a_two_view_object(tmp_path, capsys):
    """One object in 5 views, detected in only two: projected uncovered into 3 others, it is dropped by
    default (with the reason in ellipsoids.json), kept with --unexplained-misses 0 or 4; -1 is an error."""
    scene = make_scene(3, n_objects=1, n_views=5, width=320, height=240)
    for name in list(scene.cameras)[2:]:
        scene.ellipses[name] = np.zeros((0, 5))
        scene.truth[name] = np.zeros(0, np.int64)
    d = write_scene(scene, tmp_path / "scene", images="blank")
    out = tmp_path / "out"
    assert main(_args(d, out, gt=False)) == 0
    doc = json.loads((out / "ellipsoids.json").read_text())
    assert doc["ellipsoids"] == []
    assert any("not detected where it projects in 3 others" in u["reason"] for u in doc["unlocalized"])
    for n in ("0", "4"):
        assert main(_args(d, tmp_path / f"o{n}", "--unexplained-misses", n, gt=False)) == 0
        assert len(json.loads((tmp_path / f"o{n}" / "ellipsoids.json").read_text())["ellipsoids"]) == 1
    capsys.readouterr()
    assert main(_args(d, tmp_path / "bad", "--unexplained-misses", "-1", gt=False)) == 2
    assert "--unexplained-misses" in capsys.readouterr().err


def test_seed_min_score_flag_sets_which_detections_may_found_an_object(tmp_path, capsys):
    """One object in two views, both detections scoring just under the default seed score: weak, so no object
    by default (the reason names it); with --seed-min-score under their score they found it; 1.5 is an error."""
    from fusion.association import AssociationConfig

    scene = make_scene(5, n_objects=1, n_views=2, width=320, height=240)
    d = write_scene(scene, tmp_path / "scene", images="blank")
    score = AssociationConfig.seed_min_score - 0.05
    doc = json.loads((d / "detections.json").read_text())
    for view in doc["views"]:
        for det in view["detections"]:
            det["score"] = score
    (d / "detections.json").write_text(json.dumps(doc))
    assert main(_args(d, tmp_path / "default", gt=False)) == 0
    out = json.loads((tmp_path / "default" / "ellipsoids.json").read_text())
    assert out["ellipsoids"] == [] and any("never founds" in u["reason"] for u in out["unlocalized"])
    assert main(_args(d, tmp_path / "low", "--seed-min-score", f"{score - 0.05:.3f}", gt=False)) == 0
    assert len(json.loads((tmp_path / "low" / "ellipsoids.json").read_text())["ellipsoids"]) == 1
    capsys.readouterr()
    assert main(_args(d, tmp_path / "bad", "--seed-min-score", "1.5", gt=False)) == 2
    assert "--seed-min-score" in capsys.readouterr().err


def test_parser_does_not_load_gtsam():
    """``localize --help`` and argument errors stay fast: building the parser imports no GTSAM, and its
    --seed-min-score default is the association's."""
    import subprocess
    import sys

    code = ("import sys; from fusion.localize import build_parser; p = build_parser(); "
            "assert 'gtsam' not in sys.modules, 'gtsam imported'; "
            "print(p.get_default('seed_min_score'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[2])
    from fusion.association import AssociationConfig

    assert float(out.stdout.strip()) == AssociationConfig().seed_min_score


def test_custom_rrd_path_and_refine_poses(scene_dir, tmp_path):
    out, rrd = tmp_path / "out", tmp_path / "rec" / "run.rrd"
    assert main(_args(scene_dir, out, "--rrd", str(rrd), "--refine-poses", "--no-sigma")) == 0
    assert rrd.is_file() and not (out / "recording.rrd").exists()
    doc = json.loads((out / "ellipsoids.json").read_text())
    assert set(doc["camera_to_world"]) == {"view_000.png", "view_001.png", "view_002.png"}


def test_report_kinds_gating_and_spheres():
    rot = np.eye(3)
    gt = [Ellipsoid([0, 0, 0], [0.03, 0.03, 0.03], rot), Ellipsoid([0.1, 0, 0], [0.05, 0.035, 0.03], rot),
          Ellipsoid([0.3, 0, 0], [0.04, 0.037, 0.034], rot)]
    est = [Ellipsoid([0.001, 0, 0], [0.03, 0.03, 0.03], rot), Ellipsoid([0.1, 0.002, 0], [0.05, 0.035, 0.03], rot),
           Ellipsoid([0.6, 0, 0], [0.04, 0.04, 0.04], rot)]  # the last is far from everything: a false object
    rep = build_report(est, [10, 11, 12], gt, [0, 1, 2], ["apple", "pear", "apple"])
    assert rep["n_matched"] == 2 and rep["misses"] == [2] and rep["false_objects"] == [12]
    assert rep["mean"]["rotation_excluded_spheres"] == 1
    assert abs(rep["mean"]["position_error_cm"] - 0.15) < 1e-9
    assert rep["by_kind"]["pear"]["orientation_observable"] and not rep["by_kind"]["apple"]["orientation_observable"]
    md = report_markdown(rep)
    assert "| pear |" in md and "sphere(s) left out" in md


def test_detection_view_without_camera_is_rejected_by_api():
    scene = make_scene(13, n_objects=3, n_views=2)
    with pytest.raises(KeyError):
        localize_detections(scene.cameras, {"other.png": [Detection(ellipse=np.array([1.0, 1, 2, 1, 0]))]})


def test_own_fault_exit_1_and_usage_errors_exit_2(scene_dir, tmp_path, monkeypatch, capsys):
    import fusion.pipeline

    def broken(*a, **k):
        raise RuntimeError("boom")

    monkeypatch.setattr(fusion.pipeline, "localize_detections", broken)
    assert main(_args(scene_dir, tmp_path / "out")) == 1
    assert "internal error" in capsys.readouterr().err
    assert main(_args(scene_dir, tmp_path / "o3", "--spawn", "--serve")) == 2
    assert main(["--poses", "x.json"]) == 2
