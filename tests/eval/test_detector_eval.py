"""eval.detector_eval: greedy score-ordered matching and the sigma calibration figures."""
from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest

from eval.detector_eval import REFERENCE, command_line, greedy_match, sha256_prefix, sigma_calibration
from eval.metrics import parse_ground_truth


def _coco(ellipses_per_image):
    images, anns = [], []
    for i, ells in enumerate(ellipses_per_image, start=1):
        images.append({"id": i, "file_name": f"{i}.png", "width": 800, "height": 400})
        for e in ells:
            anns.append({"id": len(anns) + 1, "image_id": i, "category_id": 1, "ellipse": list(map(float, e)),
                         "bbox": [0, 0, 1, 1], "visibility": 1.0})
    return {"images": images, "annotations": anns, "categories": [{"id": 1, "name": "fruit"}]}


def test_greedy_match_takes_highest_score_first_and_respects_iou():
    gt = np.array([[50.0, 50, 20, 10, 0.3], [150.0, 50, 20, 10, 0.0]])
    pred = np.array([[50.5, 50, 20, 10, 0.3],    # good match of gt 0, low score
                     [52.0, 51, 20, 10, 0.3],    # worse match of gt 0, high score: wins gt 0
                     [300.0, 300, 20, 10, 0.0]])  # far from everything
    pairs = greedy_match(gt, pred, np.array([0.2, 0.9, 0.5]), iou=0.5)
    assert pairs == [(1, 0)]
    assert greedy_match(gt, pred, np.array([0.9, 0.2, 0.5]), iou=0.5) == [(0, 0)]
    assert greedy_match(gt, pred[:2], np.array([0.2, 0.9]), iou=0.5, gt_ignore=np.array([True, False])) == []


def test_sigma_calibration_recovers_gaussian_and_laplace_shares():
    rng = np.random.default_rng(0)
    n_img, per = 120, 10
    gts = []
    for _ in range(n_img):
        centers = np.stack(np.meshgrid(np.arange(per // 2) * 130 + 70, [80, 250]), -1).reshape(-1, 2)
        e = np.column_stack([centers, rng.uniform(45, 55, per), rng.uniform(28, 32, per), rng.uniform(-1.2, 1.2, per)])
        gts.append(e)
    gt = parse_ground_truth(_coco(gts))
    sigma = np.array([0.8, 0.6, 0.5, 0.4, 0.02])
    for dist, draw in (("gaussian", lambda s: rng.normal(0, s)),
                       ("laplace", lambda s: rng.laplace(0, s / math.sqrt(2)))):
        results = []
        for iid, e in zip(gt.image_ids, gts):
            noisy = e + draw(np.broadcast_to(sigma, e.shape))
            for k, x in enumerate(noisy):
                results.append({"image_id": iid, "ellipse": list(x), "score": float(1 - k / 100), "sigma": list(sigma)})
        cal = sigma_calibration(gt, results, iou=0.7)
        assert cal["n_matched"] == cal["n_with_sigma"] == n_img * per  # errors of ~1 px keep IoU >> 0.7
        for name, s in cal["per_parameter"].items():
            assert s["n"] == n_img * per
            assert abs(s["within_1sigma"] - REFERENCE[dist]["within_1sigma"]) < 0.05, (dist, name, s)
            assert abs(s["median_z"] - REFERENCE[dist]["median_z"]) < 0.07, (dist, name, s)
    # sigmas 4x too small: far fewer errors inside 1 sigma
    results = [{**r, "sigma": list(sigma / 4)} for r in results]
    assert sigma_calibration(gt, results)["per_parameter"]["cx"]["within_1sigma"] < 0.4


def test_theta_error_is_taken_modulo_pi():
    gt = parse_ground_truth(_coco([[[100.0, 100, 30, 10, math.pi / 2 - 0.01]]]))
    res = [{"image_id": 1, "ellipse": [100.0, 100, 30, 10, -math.pi / 2 + 0.01], "score": 1.0,
            "sigma": [1, 1, 1, 1, 0.01]}]
    cal = sigma_calibration(gt, res)
    assert cal["n_matched"] == 1
    assert cal["per_parameter"]["theta"]["median_abs_error"] == pytest.approx(0.02, abs=1e-9)
    assert cal["per_parameter"]["theta"]["within_1sigma"] == 0.0
    assert cal["per_parameter"]["theta"]["within_2sigma"] == 1.0


def test_predictions_without_sigma_are_matched_not_scored():
    gt = parse_ground_truth(_coco([[[100.0, 100, 30, 10, 0.0]]]))
    cal = sigma_calibration(gt, [{"image_id": 1, "ellipse": [100.0, 100, 30, 10, 0.0], "score": 1.0}])
    assert cal["n_matched"] == 1 and cal["n_with_sigma"] == 0
    assert cal["per_parameter"]["a"]["within_1sigma"] is None


def test_sha256_prefix_and_command_line(tmp_path):
    p = tmp_path / "w.bin"
    p.write_bytes(b"weights")
    assert sha256_prefix(p, 10) == hashlib.sha256(b"weights").hexdigest()[:10]
    assert command_line(["scripts/x.py", "--out", "a b"]).endswith("scripts/x.py --out 'a b'")
