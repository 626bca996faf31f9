"""scripts/diagnose_long_axis.py: the breakdowns of the long-axis error (by the views an object was
estimated from, without the gross errors) and of the 2D angle error by the detection's own axis ratio."""
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "scripts"))
from diagnose_long_axis import angle_error_by_own_ratio, long_axis_row  # noqa: E402


def setting(objects: list[tuple[int, str, float, int]]) -> dict:
    """One eval_3d setting: objects ``(id, kind, long axis deg, detections)``; pears are elongated
    (GT middle / largest radius 0.7), apples not (0.95)."""
    report = {"objects": [{"id": i, "gt_id": i, "kind": k, "position_error_cm": 1.0, "size_error_percent": 5.0,
                           "rotation_error_deg": 10.0, "long_axis_error_deg": a} for i, k, a, _ in objects],
              "n_ground_truth": len(objects), "n_estimated": len(objects), "n_matched": len(objects)}
    return {"setting": "s", "n_views": 3, "n_detections": 0, "n_localizable_gt": len(objects),
            "n_localizable_matched": len(objects), "n_all_views_gt": len(objects),
            "n_all_views_matched": len(objects), "n_matched_seen_in_fewer": 0, "n_false": 0, "pipeline_s": 0.0,
            "assoc_correct": 0, "assoc_placed": 0, "assoc_associable": 0,
            "gt_kinds_ratio": [[k, 0.7 if k == "pear" else 0.95] for _, k, _, _ in objects],
            "object_detections": [[i, n] for i, _, _, n in objects], "report": report}


def test_the_long_axis_row_splits_by_detections_and_leaves_out_round_kinds():
    settings = [setting([(0, "pear", 10.0, 3), (1, "pear", 80.0, 2), (2, "pear", 20.0, 2), (3, "apple", 70.0, 3)])]
    row = long_axis_row("detector", settings)
    assert row["n"] == 3  # the apple has no long axis to score
    assert row["mean_deg"] == pytest.approx(110 / 3)
    assert row["share_above_45"] == pytest.approx(1 / 3)
    assert row["mean_deg_at_most_45"] == pytest.approx(15.0)
    assert row["by_detections"]["2"] == {"n": 2, "mean_deg": 50.0, "share_above_45": 0.5}
    assert row["by_detections"]["3"] == {"n": 1, "mean_deg": 10.0, "share_above_45": 0.0}


def test_the_angle_error_is_binned_by_the_detections_own_axis_ratio():
    errors = [(60.0, 1.05, 50.0), (10.0, 1.08, np.nan), (5.0, 1.5, 8.0), (3.0, 2.0, 6.0)]
    bins = angle_error_by_own_ratio(errors)
    assert [b["n"] for b in bins] == [2, 0, 0, 2]
    assert bins[0]["mean_deg"] == pytest.approx(35.0) and bins[0]["share_above_45"] == 0.5
    assert bins[0]["median_sigma_deg"] == pytest.approx(50.0)  # a detection without a sigma is left out
    assert bins[1]["mean_deg"] is None
    assert bins[-1]["own_ratio"] == [1.3, None] and bins[-1]["median_sigma_deg"] == pytest.approx(7.0)
