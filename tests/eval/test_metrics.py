"""eval.metrics: reading sets and predictions, the metrics dict, presets, the Markdown table."""
from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from eval.metrics import (PRESETS, compute_metrics, load_ground_truth, load_predictions, metrics_markdown,
                          parse_ground_truth, parse_predictions)
from quadric_slam.errors import InputError

from .metrics_data import synthetic_set


@pytest.fixture(scope="module")
def case():
    return synthetic_set(seed=3, n_images=10)


def as_detections_json(gt: dict, preds: list, basename_only: bool = False) -> dict:
    names = {im["id"]: im["file_name"] for im in gt["images"]}
    views = []
    for iid, name in names.items():
        dets = [{"ellipse": p["ellipse"], "score": p["score"]} for p in preds if p["image_id"] == iid]
        views.append({"image": name.rsplit("/", 1)[-1] if basename_only else name, "detections": dets})
    return {"views": views}


def test_design_keys_in_percent(case):
    gt, preds = case
    m = compute_metrics(gt, preds)
    expected = (["AP_star", "AP@0.75", "AP@0.80", "AP@0.85", "AP@0.90", "AP@0.95",
                 "MR_star", "MR@0.75", "MR@0.80", "MR@0.85", "MR@0.90", "MR@0.95",
                 "AP_theta_star", "APtheta@10", "APtheta@8", "APtheta@6", "APtheta@4", "APtheta@2",
                 "MR_theta_star", "MRtheta@10", "MRtheta@8", "MRtheta@6", "MRtheta@4", "MRtheta@2",
                 "AP50:95", "MRbox_star", "MRbox@0.70", "MRbox@0.75", "MRbox@0.80", "MRbox@0.85", "MRbox@0.90"])
    assert list(m) == expected
    assert all(isinstance(v, float) and 0.0 <= v <= 100.0 for v in m.values())
    assert 1.0 < m["AP@0.75"] < 99.0  # the synthetic case is neither trivial nor hopeless
    assert m["AP@0.95"] <= m["AP@0.75"] and m["APtheta@2"] <= m["APtheta@10"] <= m["AP@0.75"]


def test_perfect_predictions(case):
    gt, _ = case
    preds = [{"image_id": a["image_id"], "ellipse": a["ellipse"], "score": 0.5 + 0.4 * (i % 2)}
             for i, a in enumerate(gt["annotations"])]
    m = compute_metrics(gt, preds)
    assert m["AP_star"] == pytest.approx(100.0) and m["AP_theta_star"] == pytest.approx(100.0)
    assert m["MR_star"] == pytest.approx(1e-8) and m["MRbox_star"] == pytest.approx(1e-8)


def test_presets_and_default_iou(case):
    gt, preds = case
    soe = compute_metrics(gt, preds, **PRESETS["soe"])
    assert "MRtheta@5" in soe and "MRtheta@1" in soe and "MRtheta@10" not in soe and "APtheta@10" in soe
    sof = compute_metrics(gt, preds, **PRESETS["sof"])
    assert [k for k in sof if k.startswith("AP@")] == ["AP@0.70", "AP@0.75", "AP@0.80", "AP@0.85", "AP@0.90"]
    assert [k for k in sof if k.startswith("APtheta@")] == [f"APtheta@{d}" for d in (45, 35, 25, 15, 5)]
    # the default IoU of AP^Theta is the first IoU threshold; 180 degrees removes the angle test
    m = compute_metrics(gt, preds, iou_range=(0.70, 0.90, 0.05), angle_range_deg=(180, 180, 0))
    assert m["APtheta@180"] == pytest.approx(m["AP@0.70"], abs=1e-12)
    m = compute_metrics(gt, preds, angle_range_deg=(180, 180, 0), default_iou=0.85)
    assert m["APtheta@180"] == pytest.approx(m["AP@0.85"], abs=1e-12)
    assert m["MRtheta@180"] == pytest.approx(m["MR@0.85"], abs=1e-12)


def test_detections_json_is_mapped_by_file_name_and_basename(case):
    gt, preds = case
    ref = compute_metrics(gt, [{k: v for k, v in p.items() if k != "category_id"} for p in preds])
    assert compute_metrics(gt, as_detections_json(gt, preds)) == ref
    assert compute_metrics(gt, as_detections_json(gt, preds, basename_only=True)) == ref


def test_load_from_files(tmp_path, case):
    import json
    gt, preds = case
    (tmp_path / "set.json").write_text(json.dumps(gt))
    (tmp_path / "pred.json").write_text(json.dumps(preds))
    g = load_ground_truth(tmp_path / "set.json")
    assert compute_metrics(g, load_predictions(tmp_path / "pred.json", g)) == compute_metrics(gt, preds)
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(InputError, match="bad.json: not valid JSON"):
        load_ground_truth(tmp_path / "bad.json")
    with pytest.raises(InputError, match="missing.json: no such annotations file"):
        load_ground_truth(tmp_path / "missing.json")


def _pred_error(gt, preds, source="pred.json"):
    with pytest.raises(InputError) as info:
        parse_predictions(preds, parse_ground_truth(gt, "set.json"), source)
    return str(info.value)


@pytest.mark.parametrize("change, message", [
    (lambda p: p[2].pop("ellipse"), "pred.json: [2].ellipse: missing"),
    (lambda p: p[2].__setitem__("ellipse", [1, 2, 3]), "pred.json: [2].ellipse: must be [cx, cy, a, b, theta]"),
    (lambda p: p[1]["ellipse"].__setitem__(0, float("nan")), "pred.json: [1].ellipse[0]: must be finite"),
    (lambda p: p[1]["ellipse"].__setitem__(2, 0.0), "pred.json: [1].ellipse[2]: semi-axis must be > 0"),
    (lambda p: p[1]["ellipse"].__setitem__(3, -2.0), "pred.json: [1].ellipse[3]: semi-axis must be > 0"),
    (lambda p: p[0].__setitem__("image_id", 12345), "pred.json: [0].image_id: unknown image id 12345"),
    (lambda p: p[0].__setitem__("score", "high"), "pred.json: [0].score: must be a number"),
    (lambda p: p[0].__setitem__("score", True), "pred.json: [0].score: must be a number"),
    (lambda p: p[0].pop("score"), "pred.json: [0].score: missing"),
    (lambda p: p[0].__setitem__("category_id", 7), "pred.json: [0].category_id: unknown category 7"),
])
def test_prediction_errors_name_file_entry_and_field(case, change, message):
    gt, preds = case
    preds = copy.deepcopy(preds)
    change(preds)
    assert _pred_error(gt, preds).startswith(message)


def test_detections_json_errors(case):
    gt, preds = case
    dets = as_detections_json(gt, preds)
    dets["views"][0]["image"] = "nowhere.png"
    assert _pred_error(gt, dets).startswith("pred.json: views[0].image: 'nowhere.png' matches no images[].file_name")
    dets = as_detections_json(gt, preds)
    dets["views"][1]["detections"] = [{"ellipse": [1, 2, 3, 4, float("inf")]}]
    assert _pred_error(gt, dets).startswith("pred.json: views[1].detections[0].ellipse: must hold finite numbers")
    dets = as_detections_json(gt, preds)
    dets["views"].append(dict(dets["views"][0]))
    assert "is listed twice" in _pred_error(gt, dets)
    assert _pred_error(gt, {"foo": 1}).startswith("pred.json: must be a COCO results list")


def test_missing_score_in_detections_json_counts_as_one(case):
    gt, _ = case
    dets = {"views": [{"image": gt["images"][0]["file_name"],
                       "detections": [{"ellipse": [30.0, 30.0, 9.0, 4.0, 0.1]}]}]}
    p = parse_predictions(dets, parse_ground_truth(gt, "set.json"))
    assert p.scores[gt["images"][0]["id"]].tolist() == [1.0]


def test_ground_truth_errors(case):
    gt, _ = case

    def err(change):
        g = copy.deepcopy(gt)
        change(g)
        with pytest.raises(InputError) as info:
            parse_ground_truth(g, "set.json")
        return str(info.value)

    assert err(lambda g: g["annotations"][0].pop("ellipse")).startswith("set.json: annotations[0].ellipse: missing")
    assert err(lambda g: g["annotations"][1].__setitem__("image_id", -5)).startswith(
        "set.json: annotations[1].image_id: unknown image id -5")
    assert err(lambda g: g["images"].append(dict(g["images"][0]))).startswith(
        f"set.json: images[{len(gt['images'])}].id: duplicate image id")
    assert err(lambda g: g["images"][0].__setitem__("width", 0)).startswith(
        "set.json: images[0].width: must be positive")
    assert err(lambda g: g.pop("annotations")).startswith("set.json: annotations: missing")
    assert err(lambda g: g["annotations"][0].__setitem__("iscrowd", 3)).startswith(
        "set.json: annotations[0].iscrowd: must be 0 or 1")


def test_several_categories_need_category_ids():
    gt, preds = synthetic_set(seed=5, n_images=4, n_categories=2)
    m = compute_metrics(gt, preds)
    assert m["AP_star"] is not None
    preds[0].pop("category_id")
    assert "[0].category_id: missing (the set has several categories)" in _pred_error(gt, preds)


def test_iscrowd_absent_or_set(case):
    gt, preds = case
    g = copy.deepcopy(gt)
    for a in g["annotations"]:
        a["iscrowd"] = 0
    assert compute_metrics(g, preds) == compute_metrics(gt, preds)  # absent == 0
    # a crowd region: predictions on it are neither true nor false positives
    g = copy.deepcopy(gt)
    crowd_img = g["images"][0]["id"]
    g["annotations"].append({"id": 5000, "image_id": crowd_img, "ellipse": [64.0, 64.0, 40.0, 30.0, 0.0],
                             "iscrowd": 1})
    p = preds + [{"image_id": crowd_img, "ellipse": [64.0, 64.0, 40.0, 30.0, 0.0], "score": 0.99}]
    assert compute_metrics(g, p)["AP@0.75"] == pytest.approx(compute_metrics(gt, preds)["AP@0.75"], abs=1e-12)
    assert compute_metrics(gt, p)["AP@0.75"] < compute_metrics(gt, preds)["AP@0.75"]


def test_no_ground_truth_gives_null():
    gt = {"images": [{"id": 1, "file_name": "a.png"}], "annotations": [], "categories": [{"id": 1}]}
    m = compute_metrics(gt, [{"image_id": 1, "ellipse": [5.0, 5.0, 3.0, 2.0, 0.0], "score": 0.4}])
    assert all(v is None for v in m.values())
    assert "| – |" in metrics_markdown(m)


def test_markdown_table(case):
    gt, preds = case
    m = compute_metrics(gt, preds, **PRESETS["soe"])
    md = metrics_markdown(m, method="Ellipse R-CNN")
    head, rule, row = md.splitlines()[:3]
    assert head.startswith("| Method | AP<sub>★</sub> | AP<sub>75</sub> |") and "MR<sup>Θ</sup><sub>4</sub>" in head
    assert head.count("|") == rule.count("|") == row.count("|") == len(m) + 2
    assert row.startswith("| Ellipse R-CNN | ") and f"{m['AP_star']:.1f}" in row
    assert not any(math.isnan(float(c)) for c in row.strip("| ").split(" | ")[1:])
    np.testing.assert_allclose(float(row.split(" | ")[1]), m["AP_star"], atol=0.05)
