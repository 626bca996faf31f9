"""``python -m eval metrics``: output files, presets, ranges, exit status 2 on bad input."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from eval.metrics import PRESETS, compute_metrics
from eval.metrics_cli import main, parse_range
from quadric_slam.errors import InputError

from .metrics_data import write_synthetic_files

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture()
def files(tmp_path):
    return write_synthetic_files(tmp_path, seed=9, n_images=6)


def test_writes_json_and_markdown(files, capsys):
    d, gt, preds = files
    assert main(["--gt", str(d / "set.json"), "--pred", str(d / "pred.json"), "--out", str(d / "out" / "m.json")]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == json.loads((d / "out" / "m.json").read_text())
    assert printed == pytest.approx(compute_metrics(gt, preds))
    md = (d / "out" / "m.md").read_text()
    assert md.startswith("| Method | AP<sub>★</sub>") and "| pred |" in md
    assert not [p.name for p in (d / "out").iterdir() if p.name.startswith(".")]  # no temporary left over


def test_preset_and_ranges(files, capsys):
    d, gt, preds = files
    assert main(["--gt", str(d / "set.json"), "--pred", str(d / "pred.json"), "--preset", "sof"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == pytest.approx(compute_metrics(gt, preds, **PRESETS["sof"]))
    assert main(["--gt", str(d / "set.json"), "--pred", str(d / "pred.json"), "--preset", "soe",
                 "--iou", "0.5:0.7", "--angles", "30:10:10", "--md", str(d / "t.md")]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == pytest.approx(compute_metrics(gt, preds, (0.5, 0.7, 0.05), (30, 10, 10)))
    assert (d / "t.md").exists()


def test_parse_range():
    assert parse_range("0.75:0.95", 0.05, "--iou") == (0.75, 0.95, 0.05)
    assert parse_range("45:5:10", 2, "--angles", (0, 180)) == (45, 5, 10)
    assert parse_range("0.5", 0.05, "--iou") == (0.5, 0.5, 0.0)
    for bad in ("a:b", "0.75:0.95:0.03", "1:2:3:4", "0.1:0.2:0", "0.5:1.5", "0:0.5", "45:5:10"):
        with pytest.raises(InputError, match="--iou"):
            parse_range(bad, 0.05, "--iou")


def test_bad_input_exits_2_with_one_line(files, capsys):
    d, gt, preds = files
    preds[3]["ellipse"][2] = -1.0
    (d / "bad.json").write_text(json.dumps(preds))
    assert main(["--gt", str(d / "set.json"), "--pred", str(d / "bad.json"), "--out", str(d / "m.json")]) == 2
    err = capsys.readouterr().err
    assert err.strip().count("\n") == 0 and "bad.json: [3].ellipse[2]: semi-axis must be > 0" in err
    assert not (d / "m.json").exists()
    assert main(["--gt", str(d / "nope.json"), "--pred", str(d / "pred.json")]) == 2
    assert main(["--gt", str(d / "set.json"), "--pred", str(d / "pred.json"), "--iou", "x"]) == 2


def test_module_entry_point(files):
    d, _, _ = files
    r = subprocess.run([sys.executable, "-m", "eval", "metrics", "--gt", str(d / "set.json"),
                        "--pred", str(d / "missing.json")], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip() == f"error: {d / 'missing.json'}: no such file"
