"""fruit.csv, report.md and the sizes plot: what ``localize`` always writes for a person to read."""
from __future__ import annotations

import csv
import io

import numpy as np

from fusion.fruit_table import BASE_COLUMNS, GT_COLUMNS, fruit_csv, fruit_rows, summary_markdown
from fusion.localize import main
from quadric_slam.scene_io import load_ellipsoids
from tests.fusion.test_localize import _args, scene_dir  # noqa: F401 - the module's scene fixture


def test_localize_always_writes_the_fruit_table(scene_dir, tmp_path):  # noqa: F811
    out = tmp_path / "out"
    assert main(_args(scene_dir, out, gt=False)) == 0
    for name in ("report.md", "fruit.csv", "fruit_sizes.png"):
        assert (out / name).is_file(), name
    assert not (out / "report.json").exists()  # errors need --gt
    records = load_ellipsoids(out / "ellipsoids.json")
    rows = list(csv.DictReader(io.StringIO((out / "fruit.csv").read_text())))
    assert list(rows[0]) == BASE_COLUMNS
    assert len(rows) == len(records)
    for row, rec in zip(rows, records):
        assert int(row["id"]) == rec.id
        assert np.allclose([float(row[f"diameter{i}_mm"]) for i in range(3)], 2000 * rec.ellipsoid.radii, rtol=1e-5)
        axes = np.array([[float(row[f"axis{i}_{c}"]) for c in "xyz"] for i in range(3)]).T
        assert np.allclose(axes, rec.ellipsoid.rotation, atol=1e-5)  # rotation columns are the axes
        assert np.isclose(float(row["volume_cm3"]), 4 / 3 * np.pi * np.prod(rec.ellipsoid.radii) * 1e6, rtol=1e-5)
        assert float(row["sigma_position_mm"]) >= 0 and int(row["views"]) == len(rec.views)
    text = (out / "report.md").read_text()
    assert f"{len(records)} fruit localized" in text and "Errors against the ground truth" not in text


def test_with_ground_truth_the_errors_join_the_table(scene_dir, tmp_path):  # noqa: F811
    out = tmp_path / "out"
    assert main(_args(scene_dir, out)) == 0
    rows = list(csv.DictReader(io.StringIO((out / "fruit.csv").read_text())))
    assert list(rows[0]) == BASE_COLUMNS + GT_COLUMNS
    assert all(float(r["position_error_cm"]) < 1e-3 for r in rows)
    assert "Errors against the ground truth" in (out / "report.md").read_text()


def test_summary_names_the_least_certain_fruit_and_handles_none():
    class O:  # a LocalizedObject's fields
        def __init__(self, i, sigma):
            from quadric_slam.ellipsoid import Ellipsoid

            self.id, self.views, self.detections, self.reprojection_rms_px = i, ["a", "b"], [], 0.5
            self.ellipsoid = Ellipsoid(np.zeros(3), np.array([0.04, 0.035, 0.03]), np.eye(3))
            self.covariance = np.eye(9) * sigma**2
    rows = fruit_rows([O(0, 0.001), O(1, 0.01)], {})
    assert np.isclose(rows[1]["sigma_position_mm"], 10.0)
    assert "least certain is fruit 1" in summary_markdown(rows, 0)
    assert rows[0]["mean_score"] is None and fruit_csv(rows, False).splitlines()[1].split(",")[11] == ""
    assert "No fruit was localized (3 detections gave no object" in summary_markdown([], 3)
    assert " 1 detection gave no object " in summary_markdown(rows, 1)
    assert "gave no object" not in summary_markdown(rows, 0)


def test_score_thresh_drops_low_scores_from_given_detections(scene_dir, tmp_path):  # noqa: F811
    import json
    import shutil

    d = tmp_path / "scene"
    shutil.copytree(scene_dir, d)
    doc = json.loads((d / "detections.json").read_text())
    n_before = sum(len(v["detections"]) for v in doc["views"])
    for v in doc["views"]:
        v["detections"][0]["score"] = 0.1
        for det in v["detections"][1:]:
            det["score"] = 0.9
    (d / "detections.json").write_text(json.dumps(doc))
    out = tmp_path / "out"
    assert main(_args(d, out, "--score-thresh", "0.5", gt=False)) == 0
    used = json.loads((out / "detections.json").read_text())
    scores = [det["score"] for v in used["views"] for det in v["detections"]]
    assert len(scores) == n_before - len(doc["views"]) and min(scores) == 0.9
    assert main(_args(d, tmp_path / "bad", "--score-thresh", "1.5", gt=False)) == 2
