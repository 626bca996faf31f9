"""The metric engine: COCO matching, AP, MR, angle criterion, ignore regions, categories."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from quadric_slam.detection_metrics import (
    COCO_RECALL_THRESHOLDS, Criteria, DetectionEvaluator, ImageDetections, angle_key, ellipse_iou_matrix_above,
    average_precision, box_iou_matrix, detection_metrics, ellipse_box_similarity, iou_key,
    log_average_miss_rate, mask_iou_matrix, match_sorted_detections, threshold_range)
from quadric_slam.iou import ellipse_iou_matrix, mask_iou, rasterize_ellipse


def far(k: int) -> list[float]:
    """An ellipse far from everything else (a sure false positive)."""
    return [1000.0 + 100 * k, 1000.0, 10.0, 5.0, 0.0]


GT_A = [50.0, 50.0, 20.0, 10.0, 0.3]
GT_B = [150.0, 60.0, 15.0, 12.0, -0.8]


def image(gt, preds, scores, **kw) -> ImageDetections:
    return ImageDetections(np.array(gt, float).reshape(-1, 5), np.array(preds, float).reshape(-1, 5),
                           np.array(scores, float), **kw)


# --------------------------------------------------------------------------- AP and MR by hand


def test_average_precision_hand_computed():
    # sorted: TP, FP, TP, FP with 3 GT: envelope 1 on recall [0, 1/3], 2/3 on (1/3, 2/3], 0 beyond
    ap = average_precision(np.array([0.9, 0.8, 0.7, 0.6]), np.array([1, 0, 1, 0], bool), 3)
    assert ap == pytest.approx((34 + 33 * 2 / 3) / 101, abs=1e-12)


def test_log_average_miss_rate_hand_computed():
    # 2 images, 3 GT; fppi after each detection 0, .5, .5, 1; miss 2/3, 2/3, 1/3, 1/3.
    # References 0.01 .. 0.316 (7 of them) see fppi 0 -> 2/3; 0.562 and 1.0 see 1/3.
    mr = log_average_miss_rate(np.array([0.9, 0.8, 0.7, 0.6]), np.array([1, 0, 1, 0], bool), 3, 2)
    assert mr == pytest.approx(math.exp((7 * math.log(2 / 3) + 2 * math.log(1 / 3)) / 9), abs=1e-12)


def test_miss_rate_is_one_before_any_detection_and_without_detections():
    # the first detection is a false positive at fppi 1 (one image): the 8 references < 1 see
    # miss rate 1 (no point yet); at fppi 1 the TP that follows counts (miss 0 -> floor 1e-10)
    mr = log_average_miss_rate(np.array([0.9, 0.1]), np.array([0, 1], bool), 1, 1)
    assert mr == pytest.approx(math.exp((8 * math.log(1.0) + math.log(1e-10)) / 9), rel=1e-12)
    assert log_average_miss_rate(np.zeros(0), np.zeros(0, bool), 4, 3) == 1.0
    assert average_precision(np.zeros(0), np.zeros(0, bool), 4) == 0.0
    assert math.isnan(average_precision(np.zeros(0), np.zeros(0, bool), 0))
    assert math.isnan(log_average_miss_rate(np.zeros(0), np.zeros(0, bool), 0, 3))


def test_perfect_detections_give_ap_one_and_mr_floor():
    ap = average_precision(np.array([0.5, 0.4]), np.array([1, 1], bool), 2)
    mr = log_average_miss_rate(np.array([0.5, 0.4]), np.array([1, 1], bool), 2, 5)
    assert ap == pytest.approx(1.0) and mr == pytest.approx(1e-10)


def test_ap_ranks_by_score_not_by_input_order():
    ap1 = average_precision(np.array([0.1, 0.9]), np.array([0, 1], bool), 1)
    assert ap1 == pytest.approx(1.0)
    ap2 = average_precision(np.array([0.9, 0.1]), np.array([0, 1], bool), 1)
    assert ap2 == pytest.approx(0.5)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(0, 1), st.booleans()), max_size=30), st.integers(1, 10))
def test_ap_and_mr_are_fractions_and_monotone_in_a_true_positive(dets, extra_gt):
    scores = np.array([d[0] for d in dets], float)
    tp = np.array([d[1] for d in dets], bool)
    n_gt = int(tp.sum()) + extra_gt
    ap = average_precision(scores, tp, n_gt)
    mr = log_average_miss_rate(scores, tp, n_gt, 3)
    assert 0.0 <= ap <= 1.0 and 0.0 < mr <= 1.0
    # one more true positive at the top score can only help
    s2, t2 = np.append(scores, 2.0), np.append(tp, True)
    assert average_precision(s2, t2, n_gt) >= ap - 1e-12
    assert log_average_miss_rate(s2, t2, n_gt, 3) <= mr + 1e-12


# --------------------------------------------------------------------------- matching


def test_greedy_match_takes_best_remaining_gt():
    sim = np.array([[0.8, 0.9],    # first (higher score): both qualify, takes GT 1 (0.9)
                    [0.7, 0.95]])  # second: GT 1 taken -> takes GT 0 at 0.7
    matched, ignored = match_sorted_detections(sim, Criteria.of([0.5, 0.75]))
    assert matched.tolist() == [[True, True], [True, False]]
    assert not ignored.any()


def test_ties_go_to_the_later_gt_as_pycocotools():
    sim = np.array([[0.9, 0.9], [0.9, 0.0]])
    matched, _ = match_sorted_detections(sim, Criteria.of([0.5]))
    # first takes GT 1 (the later of the tie), so the second can still take GT 0
    assert matched.tolist() == [[True, True]]


def test_duplicate_prediction_is_a_false_positive():
    ev = DetectionEvaluator([image([GT_A], [GT_A, GT_A], [0.9, 0.8])])
    res = ev.match(Criteria.of([0.5]))
    assert res.matched.tolist() == [[True, False]]
    assert res.ap()[0] == pytest.approx(1.0)  # the duplicate comes after full recall


def test_angle_criterion():
    rotated = list(GT_A)
    rotated[4] += np.deg2rad(7)  # IoU stays high (a = 2b), angle error 7 degrees
    ev = DetectionEvaluator([image([GT_A], [rotated], [0.9])])
    res = ev.match(Criteria.of(0.5, np.deg2rad([10, 6, 180])))
    assert res.matched[:, 0].tolist() == [True, False, True]
    np.testing.assert_allclose(res.ap(), [1.0, 0.0, 1.0])


def test_angle_failure_may_still_match_another_gt_that_passes_both():
    sim = np.array([[0.9, 0.8]])
    ang = np.deg2rad([[20.0, 1.0]])
    matched, _ = match_sorted_detections(sim, Criteria.of(0.75, np.deg2rad(5)), angle_error=ang)
    assert matched.tolist() == [[True]]
    matched, _ = match_sorted_detections(sim, Criteria.of(0.85, np.deg2rad(5)), angle_error=ang)
    assert matched.tolist() == [[False]]


def test_crowd_gt_ignores_its_matches_and_is_reusable():
    crowd = [50.0, 50.0, 20.0, 10.0, 0.3]
    im = image([crowd, GT_B], [crowd, crowd, GT_B, far(0)], [0.9, 0.8, 0.7, 0.6],
               gt_ignore=np.array([True, False]))
    res = DetectionEvaluator([im]).match(Criteria.of([0.5]))
    assert res.matched[0].tolist() == [True, True, True, False]
    assert res.ignored[0].tolist() == [True, True, False, False]
    assert res.n_gt == {0: 1}
    assert res.ap()[0] == pytest.approx(1.0)  # ignored ones don't count as false positives


def test_ordinary_gt_is_preferred_over_a_better_crowd_region():
    sim = np.array([[0.95, 0.6]])
    matched, ignored = match_sorted_detections(sim, Criteria.of([0.5]), gt_ignore=np.array([True, False]))
    assert matched.tolist() == [[True]] and ignored.tolist() == [[False]]


def test_categories_never_match_across():
    im = image([GT_A, GT_B], [GT_A, GT_B], [0.9, 0.8], gt_categories=np.array([0, 1]),
               pred_categories=np.array([1, 1]))
    res = DetectionEvaluator([im]).match(Criteria.of([0.5]))
    assert res.matched[0].tolist() == [False, True]
    # category 0: one GT, no detection -> AP 0; category 1: FP then TP -> AP 0.5; mean 0.25
    assert res.ap()[0] == pytest.approx(0.25)


def test_max_dets_keeps_the_best_scores_per_image():
    preds = [far(0), far(1), GT_A]
    full = DetectionEvaluator([image([GT_A], preds, [0.9, 0.8, 0.7])], max_dets=3).match(Criteria.of([0.5]))
    cut = DetectionEvaluator([image([GT_A], preds, [0.9, 0.8, 0.7])], max_dets=2).match(Criteria.of([0.5]))
    assert full.ap()[0] == pytest.approx(1 / 3, abs=1e-12) and cut.ap()[0] == 0.0


def test_custom_similarity_is_used_in_prediction_order():
    # similarity rows are in the image's own order; the engine sorts by score itself
    sim = {"k": np.array([[0.0], [1.0]])}
    im = image([GT_A], [far(0), far(1)], [0.1, 0.9], key="k")
    ev = DetectionEvaluator([im], similarities={"given": lambda x: sim[x.key]})
    assert ev.match(Criteria.of([0.5]), "given").ap()[0] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="shape"):
        DetectionEvaluator([im], similarities={"bad": lambda x: np.zeros((3, 3))}).match(Criteria.of([0.5]), "bad")


# --------------------------------------------------------------------------- similarities and helpers


def test_box_iou_matrix():
    a = np.array([[0, 0, 10, 10], [5, 5, 15, 15]], float)
    b = np.array([[0, 0, 10, 10], [20, 20, 30, 30], [0, 0, 5, 10]], float)
    expected = np.array([[1, 0, 0.5], [25 / 175, 0, 0]])
    np.testing.assert_allclose(box_iou_matrix(a, b), expected)


def test_ellipse_box_similarity_uses_whole_ellipse_boxes():
    # a thin ellipse rotated by 90 degrees has the same centre but a transposed box
    e = [50.0, 50.0, 20.0, 5.0, 0.0]
    r = [50.0, 50.0, 20.0, 5.0, np.pi / 2]
    s = ellipse_box_similarity(image([e], [r, e], [1, 1]))
    np.testing.assert_allclose(s[:, 0], [100 / 700, 1.0], atol=1e-9)


def test_mask_iou_matrix_matches_pairwise_mask_iou():
    ellipses = [[20, 20, 10, 5, 0.2], [25, 22, 8, 6, -0.4], [50, 50, 4, 3, 0]]
    masks = np.stack([rasterize_ellipse(np.array(e, float), 64, 64) for e in ellipses])
    m = mask_iou_matrix(masks, masks)
    for i in range(3):
        for j in range(3):
            assert m[i, j] == pytest.approx(mask_iou(masks[i], masks[j]))


def test_threshold_range_and_keys():
    np.testing.assert_allclose(threshold_range(0.75, 0.95, 0.05), [0.75, 0.8, 0.85, 0.9, 0.95])
    np.testing.assert_allclose(threshold_range(45, 5, 10), [45, 35, 25, 15, 5])
    np.testing.assert_allclose(threshold_range(0.7, 0.7, 0), [0.7])
    with pytest.raises(ValueError):
        threshold_range(0.75, 0.95, 0.03)
    assert iou_key("AP", threshold_range(0.75, 0.95, 0.05)[1]) == "AP@0.80"
    assert angle_key("APtheta", 10.0) == "APtheta@10" and angle_key("MRtheta", 2.5) == "MRtheta@2.5"


# --------------------------------------------------------------------------- the metric dict


def test_metric_dict_keys_and_theta_180_equals_ap():
    rng = np.random.default_rng(3)
    images = []
    for _ in range(6):
        gt = np.array([GT_A, GT_B]) + np.c_[rng.normal(0, 3, (2, 2)), np.zeros((2, 3))]
        pred = gt + rng.normal(0, [1.5, 1.5, 1.0, 1.0, 0.1], (2, 5))
        pred[:, 2:4] = np.abs(pred[:, 2:4])
        images.append(image(gt, np.r_[pred, [far(0)]], rng.uniform(size=3)))
    m = detection_metrics(images, angle_thresholds_deg=[180, 10, 2], mr_angle_thresholds_deg=[180, 5])
    assert list(m)[:6] == ["AP_star", "AP@0.75", "AP@0.80", "AP@0.85", "AP@0.90", "AP@0.95"]
    assert {"MR_star", "MR@0.95", "AP_theta_star", "APtheta@180", "APtheta@2", "MR_theta_star",
            "MRtheta@180", "MRtheta@5", "AP50:95", "MRbox_star", "MRbox@0.70", "MRbox@0.90"} <= set(m)
    assert "MRtheta@10" not in m
    assert m["APtheta@180"] == pytest.approx(m["AP@0.75"], abs=1e-12)
    assert m["MRtheta@180"] == pytest.approx(m["MR@0.75"], abs=1e-12)
    assert m["APtheta@2"] <= m["APtheta@10"] <= m["APtheta@180"]
    assert m["AP@0.95"] <= m["AP@0.75"] and m["MR@0.95"] >= m["MR@0.75"]
    assert m["AP_star"] == pytest.approx(np.mean([m[iou_key("AP", t)] for t in threshold_range(.75, .95, .05)]))
    assert all(v is None or 0 <= v <= 100 for v in m.values())


def test_metric_dict_without_ground_truth_is_none():
    m = detection_metrics([image(np.zeros((0, 5)), [far(0)], [0.5])])
    assert m["AP_star"] is None and m["MR@0.75"] is None and m["APtheta@10"] is None


def test_recall_thresholds_are_cocos():
    assert len(COCO_RECALL_THRESHOLDS) == 101 and COCO_RECALL_THRESHOLDS[1] == pytest.approx(0.01)


def test_iou_matrix_above_floor_is_exact_where_it_matters():
    rng = np.random.default_rng(5)
    n = 40
    major = rng.uniform(5, 25, n)
    a = np.c_[rng.uniform(0, 100, (n, 2)), major, major * rng.uniform(0.5, 1, n), rng.uniform(-1.5, 1.5, n)]
    b = a + rng.normal(0, [1.5, 1.5, 1.5, 0.5, 0.2], (n, 5))
    b[:, 2:4] = np.abs(b[:, 2:4]) + 0.5
    exact = ellipse_iou_matrix(a, b)
    for floor in (0.3, 0.5, 0.75):
        fast = ellipse_iou_matrix_above(a, b, floor)
        keep = exact >= floor
        assert keep.sum() >= 5  # the floor keeps some pairs and drops others
        np.testing.assert_allclose(fast[keep], exact[keep], atol=1e-12)
        assert np.all(fast[~keep] < floor)
        assert np.count_nonzero(fast) < np.count_nonzero(exact)
