"""The exit-2 promise on hostile input (issue 14's cases): exit 2, one line naming the file, entry and
field, no traceback, nothing written; in `localize`, `python -m detector detect` and `eval metrics`."""
from __future__ import annotations

import json
import os
import shutil
import struct
import zlib
from pathlib import Path

import pytest

from detector.__main__ import main as detector_main
from eval.metrics_cli import main as metrics_main
from fusion.localize import main as localize_main
from tests.eval.metrics_data import write_synthetic_files
from eval.fusion_scenes import make_scene, write_scene


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    return write_scene(make_scene(21, n_objects=5, n_views=3, width=160, height=120), tmp_path_factory.mktemp("scene"),
                       images="blank")


def _copy(scene_dir: Path, tmp_path: Path) -> Path:
    d = tmp_path / "scene"
    shutil.copytree(scene_dir, d)
    return d


def _assert_one_line(capsys, *words: str) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "Traceback" not in err[0]
    for w in words:
        assert w in err[0], (w, err[0])
    return err[0]


def _raw_edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))


def _png_header_claiming(w: int, h: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + struct.pack(">I", len(ihdr)) + b"IHDR" + ihdr
            + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr)) + b"\x00" * 64)


def _localize(d: Path, out: Path, *extra: str) -> int:
    return localize_main(["--views", str(d), "--poses", str(d / "poses.json"),
                          "--detections", str(d / "detections.json"), "--out", str(out), "--quiet", *extra])


@pytest.mark.parametrize("case, words", [
    ("width_400_digits", ["poses.json", "width", "out of range", "400 digits"]),
    ("ellipse_400_digits", ["detections.json", "views[0].detections[0]", "ellipse", "out of range"]),
    ("json_5000_digits", ["detections.json", "invalid JSON"]),
    ("object_id_2_70", ["detections.json", "views[0].detections[0]", "object_id", "out of range"]),
    ("png_60000", ["view_001.png", "60000x60000"]),
    ("corrupt_png", ["view_002.png", "cannot be decoded"]),
    ("symlink_outside", ["poses.json", "views[0]", "image", "outside the views folder"]),
    ("out_under_a_file", ["--out", "is a file"]),
])
def test_localize_hostile_inputs_exit_2(scene_dir, tmp_path, capsys, case, words):
    d = _copy(scene_dir, tmp_path)
    out = tmp_path / "out"
    if case == "width_400_digits":
        poses = json.loads((d / "poses.json").read_text())
        _raw_edit(d / "poses.json", f'"width": {poses["width"]}', '"width": ' + "9" * 400)
    elif case == "ellipse_400_digits":
        dets = json.loads((d / "detections.json").read_text())
        dets["views"][0]["detections"][0]["ellipse"][0] = "__BIG__"
        (d / "detections.json").write_text(json.dumps(dets).replace('"__BIG__"', "7" * 400))
    elif case == "json_5000_digits":
        dets = json.loads((d / "detections.json").read_text())
        dets["views"][0]["detections"][0]["score"] = "__BIG__"
        (d / "detections.json").write_text(json.dumps(dets).replace('"__BIG__"', "1" * 5000))
    elif case == "object_id_2_70":
        dets = json.loads((d / "detections.json").read_text())
        dets["views"][0]["detections"][0]["object_id"] = 2**70
        (d / "detections.json").write_text(json.dumps(dets))
    elif case == "png_60000":
        (d / "view_001.png").write_bytes(_png_header_claiming(60000, 60000))
    elif case == "corrupt_png":
        data = bytearray((d / "view_002.png").read_bytes())
        data[45:70] = b"\xff" * 25
        (d / "view_002.png").write_bytes(bytes(data))
    elif case == "symlink_outside":
        secret = tmp_path / "secret.png"
        shutil.copy(d / "view_000.png", secret)
        (d / "view_000.png").unlink()
        os.symlink(secret, d / "view_000.png")
    elif case == "out_under_a_file":
        (tmp_path / "afile").write_text("x")
        out = tmp_path / "afile" / "out"
    assert _localize(d, out) == 2
    _assert_one_line(capsys, *words)
    assert not out.exists() or not any(out.iterdir())


def test_localize_unwritable_out_exit_2(scene_dir, tmp_path, capsys):
    """A folder that cannot be written (here /proc, read-only even for root) fails before any work."""
    d = _copy(scene_dir, tmp_path)
    assert _localize(d, Path("/proc/ellipse_rcnn_out")) == 2
    _assert_one_line(capsys, "--out", "not writable")
    assert detector_main(["detect", "--images", str(d), "--out", "/proc/ellipse_rcnn_dets.json"]) == 2
    _assert_one_line(capsys, "--out", "not writable")


def test_localize_rrd_naming_a_folder_exit_2(scene_dir, tmp_path, capsys):
    d = _copy(scene_dir, tmp_path)
    (tmp_path / "rrd_dir").mkdir()
    assert _localize(d, tmp_path / "out", "--rrd", str(tmp_path / "rrd_dir")) == 2
    _assert_one_line(capsys, "--rrd", "folder")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("field, value, words", [("image_size", "big", ["integer"]),
                                                 ("target_fruit_px", "big", ["positive number"]),
                                                 ("target_fruit_px", -40, ["positive number"]),
                                                 ("fruit_px", 0, ["positive number"])])
def test_weights_config_with_a_bad_value_exit_2(scene_dir, tmp_path, capsys, field, value, words):
    from detector.inference import DEFAULT_WEIGHTS

    d = _copy(scene_dir, tmp_path)
    w = tmp_path / "w.safetensors"
    shutil.copy(DEFAULT_WEIGHTS, w)
    cfg = json.loads(Path(DEFAULT_WEIGHTS).with_suffix(".json").read_text())
    cfg["model"][field] = value
    w.with_suffix(".json").write_text(json.dumps(cfg))
    code = localize_main(["--views", str(d), "--poses", str(d / "poses.json"), "--weights", str(w),
                          "--out", str(tmp_path / "out"), "--quiet"])
    assert code == 2
    _assert_one_line(capsys, "w.json", field, *words)


@pytest.mark.parametrize("case, words", [("a_folder", ["--out", "folder"]),
                                         ("under_a_file", ["--out", "not a folder"])])
def test_detect_out_checked_before_the_model_loads(scene_dir, tmp_path, capsys, case, words):
    if case == "a_folder":
        out = tmp_path / "dets"
        out.mkdir()
    else:
        (tmp_path / "f").write_text("x")
        out = tmp_path / "f" / "dets.json"
    assert detector_main(["detect", "--images", str(scene_dir), "--out", str(out)]) == 2
    _assert_one_line(capsys, *words)


@pytest.fixture()
def metric_files(tmp_path):
    return write_synthetic_files(tmp_path, seed=3, n_images=3)


def test_metrics_hostile_inputs_exit_2(metric_files, capsys):
    d, gt, preds = metric_files
    (d / "latin1.json").write_bytes(b'[{"image_id": 1, "caf\xe9": 1}]')
    assert metrics_main(["--gt", str(d / "set.json"), "--pred", str(d / "latin1.json")]) == 2
    _assert_one_line(capsys, "latin1.json", "UTF-8")
    bad = [dict(p) for p in preds]
    bad[0]["category_id"] = [1]
    (d / "cat.json").write_text(json.dumps(bad))
    assert metrics_main(["--gt", str(d / "set.json"), "--pred", str(d / "cat.json")]) == 2
    _assert_one_line(capsys, "cat.json", "[0]", "category_id")
    gt_bad = json.loads(json.dumps(gt))
    gt_bad["annotations"][0]["category_id"] = [1]
    (d / "set_bad.json").write_text(json.dumps(gt_bad))
    assert metrics_main(["--gt", str(d / "set_bad.json"), "--pred", str(d / "pred.json")]) == 2
    _assert_one_line(capsys, "set_bad.json", "annotations[0]", "category_id")
    assert metrics_main(["--gt", str(d / "set.json"), "--pred", str(d / "pred.json"), "--iou", "0.5:1.5"]) == 2
    _assert_one_line(capsys, "--iou", "(0, 1]")
    assert metrics_main(["--gt", str(d / "set.json"), "--pred", str(d / "pred.json"), "--out", str(d)]) == 2
    _assert_one_line(capsys, "--out", "folder")


def test_metrics_duplicates_beyond_max_dets_give_what_the_kept_ones_give(metric_files, capsys):
    """5,000 copies of one prediction: only the best max_dets are matched (and only they are compared)."""
    d, gt, preds = metric_files
    iid = preds[0]["image_id"]
    dup = [p for p in preds if p["image_id"] != iid] + [dict(preds[0], score=0.5)] * 5000
    kept = [p for p in preds if p["image_id"] != iid] + [dict(preds[0], score=0.5)] * 100
    for name, rows in (("dup.json", dup), ("kept.json", kept)):
        (d / name).write_text(json.dumps(rows))
        assert metrics_main(["--gt", str(d / "set.json"), "--pred", str(d / name),
                             "--out", str(d / (name + ".out"))]) == 0
    capsys.readouterr()
    assert json.loads((d / "dup.json.out").read_text()) == json.loads((d / "kept.json.out").read_text())
