"""One test per ablation switch of ``ModelConfig``: each fails when the model ignores the switch.

Two tiny models are built with the same seed, differing only in the switch; the second takes every
tensor of the first that it has with the same shape, so what differs is the switch alone. Each test
checks that the switch changes what it should (outputs or losses) and, where meaningful, leaves the
rest unchanged (e.g. attention changes the classifier's logits, never the ellipse offsets).
"""
from __future__ import annotations

import copy
from dataclasses import replace

import pytest
import torch

from detector.model import build_model

from .test_model import FAST, draw_scene

BASE = replace(FAST, score_thresh=0.0)


@pytest.fixture(scope="module")
def scenes():
    return [draw_scene(s) for s in range(2)]


def twins(**switch) -> tuple[torch.nn.Module, torch.nn.Module]:
    """The default model and the one with ``switch``, sharing every tensor of the same name and shape."""
    torch.manual_seed(0)
    base = build_model(BASE)
    torch.manual_seed(0)
    other = build_model(replace(BASE, **switch))
    own = other.state_dict()
    shared = {k: v for k, v in base.state_dict().items() if k in own and own[k].shape == v.shape}
    other.load_state_dict(shared, strict=False)
    return base, other


def run_eval(model: torch.nn.Module, images: list[torch.Tensor]) -> dict:
    """Eval-mode pass: the ellipse head's raw outputs, the regions given to the square RoIAlign, the
    RPN's proposals and the final detections."""
    seen: dict = {}
    model = copy.deepcopy(model).eval()  # a copy: the caller's model keeps no hooks
    heads = model.roi_heads
    heads.ellipse_head.register_forward_hook(lambda m, i, o: seen.update(head=dict(o)))
    heads.square_pool.register_forward_hook(lambda m, i, o: seen.update(regions=torch.cat(i[1])))
    model.rpn.register_forward_hook(lambda m, i, o: seen.update(proposals=torch.cat(o[0])))
    with torch.no_grad():
        seen["detections"] = model(images)
    return seen


def run_train(model: torch.nn.Module, images, targets) -> dict[str, torch.Tensor]:
    """Train-mode losses of one batch with the RoI sampling seeded (on a copy of the model)."""
    model = copy.deepcopy(model).train()
    torch.manual_seed(1)
    return {k: v.detach() for k, v in model(list(images), [dict(t) for t in targets]).items()}


def close(a: torch.Tensor, b: torch.Tensor) -> bool:
    return a.shape == b.shape and torch.allclose(a, b, atol=1e-6, rtol=1e-5)


def test_refine_region_pools_the_refined_box_not_the_proposal(scenes):
    base, other = twins(refine_region=False)
    images, targets = zip(*scenes)
    a, b = run_eval(base, list(images)), run_eval(other, list(images))
    assert close(b["regions"], b["proposals"])  # without R: the ellipse is regressed from the proposal
    assert not close(a["regions"], a["proposals"])  # with R: from the refined visible box
    assert close(a["proposals"], b["proposals"])
    la, lb = run_train(base, images, targets), run_train(other, images, targets)
    assert torch.equal(la["loss_box_reg"], lb["loss_box_reg"])
    assert torch.equal(la["loss_objectness"], lb["loss_objectness"])
    assert not torch.equal(la["loss_ellipse"], lb["loss_ellipse"])


@pytest.mark.parametrize("switch", [dict(attention=False), dict(concat_ellipse_features=False),
                                    dict(deepparts_patterns=5)], ids=["attention", "concat_ellipse_features",
                                                                      "deepparts_patterns"])
def test_classifier_switches_change_the_scores_and_not_the_ellipses(switch, scenes):
    base, other = twins(**switch)
    images, _ = zip(*scenes)
    a, b = run_eval(base, list(images)), run_eval(other, list(images))
    assert close(a["head"]["offsets"], b["head"]["offsets"])  # f_e and the offsets do not see the switch
    assert not close(a["head"]["class_logits"], b["head"]["class_logits"])
    if "concat_ellipse_features" in switch:
        width = base.roi_heads.ellipse_head.cls_score.in_features
        assert other.roi_heads.ellipse_head.cls_score.in_features * 2 == width  # f_c alone, not [f_c, f_e]


def test_occlusion_head_adds_the_mask_and_its_loss(scenes):
    base, other = twins(occlusion_head=False)
    images, targets = zip(*scenes)
    a, b = run_eval(base, list(images)), run_eval(other, list(images))
    assert "mask_logits" in a["head"] and "mask_logits" not in b["head"]
    assert close(a["head"]["offsets"], b["head"]["offsets"])  # the same encoder feeds the regressor
    assert not close(a["head"]["class_logits"], b["head"]["class_logits"])  # attention from f_l vs from f_r
    la, lb = run_train(base, images, targets), run_train(other, images, targets)
    assert "loss_occlusion" in la and "loss_occlusion" not in lb
    assert torch.equal(la["loss_ellipse"], lb["loss_ellipse"])


def _set_offset_bias(model: torch.nn.Module, index: int, value: float, zero_weight: bool = False) -> None:
    layer = model.roi_heads.ellipse_head.offsets
    with torch.no_grad():
        layer.bias[index] = value
        if zero_weight:
            layer.weight[index] = 0.0


def test_five_offsets_hold_delta_s_at_zero(scenes):
    base, other = twins(visibility_scale=False)
    for m in (base, other):
        _set_offset_bias(m, 4, -0.5)  # delta_s = -0.5: s' = 2 exp(-0.5) - 1 = 0.21
    images, targets = zip(*scenes)
    a, b = run_eval(base, list(images)), run_eval(other, list(images))
    ea, eb = a["detections"][0]["ellipses"], b["detections"][0]["ellipses"]
    assert torch.equal(a["detections"][0]["scores"], b["detections"][0]["scores"])
    assert bool((ea[:, 2] > 3 * eb[:, 2]).all())  # Q_l / s' with s' = 0.21 against s = 1
    # the five-offset model is the six-offset one whose delta_s is exactly 0
    _set_offset_bias(base, 4, 0.0, zero_weight=True)
    for da, db in zip(run_eval(base, list(images))["detections"], b["detections"]):
        assert torch.equal(da["ellipses"], db["ellipses"])
    la, lb = run_train(base, images, targets), run_train(other, images, targets)
    assert not torch.equal(la["loss_ellipse"], lb["loss_ellipse"])  # target delta_s: log((s + 1) / 2) vs 0


def test_angle_rectification_changes_only_the_loss(scenes):
    base, other = twins(angle_rectification=False)
    for m in (base, other):
        _set_offset_bias(m, 5, 0.45)  # predicted delta_Theta = 0.45 (81 degrees)
    images, targets = zip(*scenes)
    targets = [dict(t, ellipses=torch.cat([t["ellipses"][:, :4], torch.full_like(t["ellipses"][:, 4:], -1.4)], 1))
               for t in targets]  # delta*_Theta = -0.45: the same axis up to 18 degrees, 162 degrees apart
    a, b = run_eval(base, list(images)), run_eval(other, list(images))
    for da, db in zip(a["detections"], b["detections"]):
        assert torch.equal(da["ellipses"], db["ellipses"])
    la, lb = run_train(base, images, targets), run_train(other, images, targets)
    assert float(lb["loss_ellipse"]) > 1.5 * float(la["loss_ellipse"])  # rho folds 0.9 to -0.1
    assert torch.equal(la["loss_classifier"], lb["loss_classifier"])


@pytest.mark.parametrize("switch", [dict(feature_region="resized_box"), dict(zero_padding=False)],
                         ids=["feature_region", "zero_padding"])
def test_feature_switches_change_the_pooled_features(switch, scenes):
    base, other = twins(**switch)
    images, targets = zip(*scenes)
    a, b = run_eval(base, list(images)), run_eval(other, list(images))
    assert close(a["regions"], b["regions"])
    assert not close(a["head"]["offsets"], b["head"]["offsets"])
    la, lb = run_train(base, images, targets), run_train(other, images, targets)
    assert not torch.equal(la["loss_ellipse"], lb["loss_ellipse"])
