"""Ellipse R-CNN model: losses for every ablation, eval outputs, and a tiny overfit on drawn images."""
import math
from dataclasses import replace

import cv2
import numpy as np
import pytest
import torch

from detector.config import ModelConfig
from detector.model import build_model
from quadric_slam.iou import ellipse_iou_matrix

# a lean configuration so the tests run fast on 2 cores
FAST = ModelConfig(rpn_pre_nms_top_n_train=200, rpn_post_nms_top_n_train=100, rpn_pre_nms_top_n_test=100,
                   rpn_post_nms_top_n_test=50, box_batch_size_per_image=64, rpn_batch_size_per_image=64)

ABLATIONS = {
    "full": {},
    "without_R": dict(refine_region=False),
    "with_R": dict(occlusion_head=False, attention=False),
    "no_zero_padding": dict(zero_padding=False),
    "deepparts": dict(attention=False, deepparts_patterns=45),
    "senet": dict(occlusion_head=False, attention=True),
    "star": dict(concat_ellipse_features=False),
    "no_sigma": dict(predict_sigma=False),
    "angle_vector": dict(angle_vector_head=True),
    # the regression strategies of Fig. 7
    "fig7_a": dict(feature_region="resized_box", visibility_scale=False, angle_rectification=False,
                   refine_region=False, occlusion_head=False, attention=False),
    "fig7_c": dict(visibility_scale=False, refine_region=False, occlusion_head=False, attention=False),
    "resized_box_with_occlusion_head": dict(feature_region="resized_box"),
}


def draw_scene(seed: int, size: int = 128) -> tuple[torch.Tensor, dict]:
    """Filled ellipses painted back to front on noise; visible box = bbox of each visible pixel set
    (pixel centres at integer coordinates, so a pixel spans +-0.5)."""
    g = np.random.default_rng(seed)
    img = (g.uniform(0.2, 0.4, (size, size, 3)) * 255).astype(np.uint8)
    labels = np.full((size, size), -1, np.int32)
    ellipses = []
    for k in range(3):
        for _ in range(100):
            a, b = g.uniform(14, 26), g.uniform(9, 14)
            cx, cy = g.uniform(24, size - 24, 2)
            if all(math.hypot(cx - e[0], cy - e[1]) > 0.8 * (a + e[2]) for e in ellipses):
                break
        th = g.uniform(-math.pi / 2, math.pi / 2)
        ellipses.append([round(cx), round(cy), round(a), round(b), th])
        colour = tuple(int(c) for c in g.uniform(120, 255, 3))
        e = ellipses[-1]
        cv2.ellipse(img, (e[0], e[1]), (e[2], e[3]), math.degrees(th), 0, 360, colour, -1)
        m = np.zeros((size, size), np.uint8)
        cv2.ellipse(m, (e[0], e[1]), (e[2], e[3]), math.degrees(th), 0, 360, 1, -1)
        labels[m > 0] = k
    boxes, keep = [], []
    for k in range(3):
        ys, xs = np.nonzero(labels == k)
        if len(xs) < 30:
            continue
        keep.append(k)
        boxes.append([xs.min() - 0.5, ys.min() - 0.5, xs.max() + 0.5, ys.max() + 0.5])
    ell = np.array(ellipses, float)[keep]
    image = torch.from_numpy(img).permute(2, 0, 1).float() / 255
    target = {"boxes": torch.tensor(boxes, dtype=torch.float32), "labels": torch.ones(len(keep), dtype=torch.int64),
              "ellipses": torch.tensor(ell, dtype=torch.float32)}
    return image, target


@pytest.fixture(scope="module")
def scenes():
    return [draw_scene(s) for s in range(2)]


@pytest.mark.parametrize("name", list(ABLATIONS))
def test_train_mode_gives_finite_losses_for_each_ablation(name, scenes):
    torch.manual_seed(0)
    cfg = replace(FAST, **ABLATIONS[name])
    model = build_model(cfg).train()
    images, targets = zip(*scenes)
    losses = model(list(images), list(targets))
    expected = {"loss_objectness", "loss_rpn_box_reg", "loss_classifier", "loss_box_reg", "loss_ellipse"}
    if cfg.occlusion_head:
        expected.add("loss_occlusion")
    if cfg.predict_sigma:
        expected.add("loss_sigma")
    if cfg.angle_vector_head:
        expected.add("loss_angle_vector")
    assert set(losses) == expected
    assert all(v.ndim == 0 and bool(torch.isfinite(v)) for v in losses.values())
    assert float(losses["loss_ellipse"].detach()) > 0
    sum(losses.values()).backward()
    head = model.roi_heads.ellipse_head
    assert head.offsets.weight.grad is not None and bool(head.offsets.weight.grad.abs().sum() > 0)
    assert bool(head.cls_score.weight.grad.abs().sum() > 0)


def test_image_without_objects_trains(scenes):
    model = build_model(FAST).train()
    empty = {"boxes": torch.zeros(0, 4), "labels": torch.zeros(0, dtype=torch.int64), "ellipses": torch.zeros(0, 5)}
    losses = model([scenes[0][0], torch.rand(3, 128, 128)], [scenes[0][1], empty])
    assert all(bool(torch.isfinite(v)) for v in losses.values())


def test_bad_targets_are_refused(scenes):
    model = build_model(FAST).train()
    t = dict(scenes[0][1])
    t["ellipses"] = t["ellipses"][:, :4]
    with pytest.raises(ValueError, match="ellipses"):
        model([scenes[0][0]], [t])


@pytest.mark.parametrize("predict_sigma", [True, False])
def test_eval_mode_output_shapes(predict_sigma):
    model = build_model(replace(FAST, predict_sigma=predict_sigma, score_thresh=0.0)).eval()
    with torch.no_grad():
        out = model([torch.rand(3, 128, 128), torch.rand(3, 96, 160)])
    assert len(out) == 2
    for det, (h, w) in zip(out, [(128, 128), (96, 160)]):
        n = len(det["scores"])
        assert 0 < n <= FAST.detections_per_img
        assert det["boxes"].shape == (n, 4) and det["ellipses"].shape == (n, 5) and det["labels"].shape == (n,)
        assert det["labels"].dtype == torch.int64
        assert ("sigmas" in det) == predict_sigma
        if predict_sigma:
            assert det["sigmas"].shape == (n, 5) and bool((det["sigmas"] > 0).all())
        e = det["ellipses"]
        assert bool((e[:, 2] >= e[:, 3]).all()) and bool((e[:, 3] > 0).all())
        assert bool((e[:, 4] > -math.pi / 2).all()) and bool((e[:, 4] <= math.pi / 2).all())
        b = det["boxes"]
        assert bool((b[:, 0] >= 0).all()) and bool((b[:, 2] <= w).all()) and bool((b[:, 3] <= h).all())
        assert bool((det["scores"][:-1] >= det["scores"][1:]).all())


def test_tiny_overfit_brings_predictions_onto_the_ground_truth(scenes):
    torch.manual_seed(0)
    torch.set_num_threads(2)
    model = build_model(replace(FAST, box_batch_size_per_image=32, rpn_post_nms_top_n_train=64))
    images, targets = map(list, zip(*scenes))
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=0.0)
    first = None
    model.train()
    iters = 180
    for it in range(iters):
        if it == 3 * iters // 4:
            for group in opt.param_groups:
                group["lr"] = 2e-4
        losses = model(images, targets)
        opt.zero_grad()
        sum(losses.values()).backward()
        opt.step()
        if first is None:
            first = {k: float(v) for k, v in losses.items()}
    last = {k: float(v) for k, v in losses.items()}
    for key in ("loss_classifier", "loss_ellipse", "loss_occlusion", "loss_objectness"):
        assert last[key] < 0.5 * first[key], (key, first[key], last[key])
    model.eval()
    with torch.no_grad():
        out = model(images)
    for det, t in zip(out, targets):
        keep = det["scores"] > 0.5
        iou = ellipse_iou_matrix(t["ellipses"].numpy(), det["ellipses"][keep].numpy())
        assert iou.shape[1] > 0
        assert (iou.max(axis=1) > 0.7).all(), iou.max(axis=1)
