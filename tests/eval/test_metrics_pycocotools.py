"""Cross-check: our AP equals pycocotools' segm AP given the same rasterised masks."""
from __future__ import annotations

import contextlib
import io

import numpy as np
import pytest
from pycocotools import mask as mask_utils
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval

from eval.metrics import compute_metrics, parse_ground_truth, parse_predictions
from quadric_slam.detection_metrics import ellipse_mask_similarity, iou_key, threshold_range
from quadric_slam.iou import rasterize_ellipse

from .metrics_data import synthetic_set


def _rle(ellipse, size):
    mask = rasterize_ellipse(np.asarray(ellipse, float), size, size)
    rle = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
    rle["counts"] = rle["counts"].decode("ascii")
    return rle


def coco_segm_ap(gt: dict, preds: list, iou_thresholds, size: int) -> float:
    """pycocotools' stats[0] (areaRng all, maxDets 100) with params.iouThrs = ``iou_thresholds``."""
    data = {k: v for k, v in gt.items()}
    data["annotations"] = []
    for a in gt["annotations"]:
        rle = _rle(a["ellipse"], size)
        data["annotations"].append(dict(a, segmentation=rle, area=float(mask_utils.area(rle)), iscrowd=0))
    with contextlib.redirect_stdout(io.StringIO()):
        coco_gt = COCO()
        coco_gt.dataset = data
        coco_gt.createIndex()
        coco_dt = coco_gt.loadRes([dict(p, segmentation=_rle(p["ellipse"], size)) for p in preds])
        ev = COCOeval(coco_gt, coco_dt, "segm")
        ev.params.iouThrs = np.asarray(iou_thresholds, float)
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    return 100.0 * ev.stats[0]


@pytest.fixture(scope="module")
def mask_case():
    size = 96
    gt, preds = synthetic_set(seed=7, n_images=24, size=size, n_categories=2)
    # plus an image with clutter only and one with ground truth only
    gt["images"] += [{"id": 1, "file_name": "clutter.png", "width": size, "height": size},
                     {"id": 2, "file_name": "missed.png", "width": size, "height": size}]
    preds.append({"image_id": 1, "category_id": 1, "ellipse": [40.0, 40.0, 12.0, 8.0, 0.2], "score": 0.95})
    gt["annotations"].append({"id": 9999, "image_id": 2, "category_id": 2, "ellipse": [50.0, 45.0, 14.0, 9.0, -0.4]})
    g = parse_ground_truth(gt, "gt")
    p = parse_predictions(preds, g, "pred")
    return gt, preds, g, p, size


@pytest.mark.parametrize("rng", [(0.5, 0.95, 0.05), (0.75, 0.95, 0.05), (0.70, 0.90, 0.05), (0.6, 0.6, 0.0)])
def test_ap_equals_pycocotools_segm_ap_on_the_same_masks(mask_case, rng):
    gt, preds, g, p, size = mask_case
    thresholds = threshold_range(*rng)
    ours = compute_metrics(g, p, iou_range=rng, similarity=ellipse_mask_similarity, box_iou_range=None)
    theirs = coco_segm_ap(gt, preds, thresholds, size)
    assert ours["AP_star"] == pytest.approx(theirs, abs=1e-6 * 100)
    assert 5.0 < theirs < 95.0  # a case with both hits and misses
    for t in thresholds:
        assert ours[iou_key("AP", t)] == pytest.approx(coco_segm_ap(gt, preds, [t], size), abs=1e-4)
    if rng == (0.5, 0.95, 0.05):
        assert ours["AP50:95"] == pytest.approx(theirs, abs=1e-4)


def test_ellipse_iou_ap_is_close_to_mask_ap_for_large_ellipses():
    size = 256
    gt, preds = synthetic_set(seed=11, n_images=12, size=size, min_axis=40, max_axis=90, max_gt=3)
    g = parse_ground_truth(gt, "gt")
    p = parse_predictions(preds, g, "pred")
    exact = compute_metrics(g, p, iou_range=(0.5, 0.95, 0.05), box_iou_range=None)
    masks = compute_metrics(g, p, iou_range=(0.5, 0.95, 0.05), similarity=ellipse_mask_similarity,
                            box_iou_range=None)
    assert exact["AP_star"] == pytest.approx(masks["AP_star"], abs=2.0)
    assert exact["AP_star"] == pytest.approx(coco_segm_ap(gt, preds, threshold_range(0.5, 0.95, 0.05), size), abs=2.0)
    assert exact["MR_star"] == pytest.approx(masks["MR_star"], abs=3.0)
