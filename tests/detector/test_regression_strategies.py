"""The regression-strategy switches of Fig. 7: five offsets (Eq. 6), the loss without angle
rectification, and RoIAlign over the resized box instead of the extended square."""
import math
from dataclasses import replace

import pytest
import torch

from detector.config import ModelConfig
from detector.ellipse_coder import decode_ellipses, encode_ellipses
from detector.ellipse_roi import SquareRoIAlign
from detector.losses import ellipse_offset_residuals, ellipse_regression_loss
from detector.model import build_model

from .test_model import FAST, draw_scene


def test_plain_angle_difference_separates_plus_and_minus_half_pi():
    pred = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0, 0.4999]])
    target = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0, -0.5]])
    assert float(ellipse_offset_residuals(pred, target)[0, -1].abs()) < 1e-3  # rho: the same axis
    assert float(ellipse_offset_residuals(pred, target, rectify=False)[0, -1]) == pytest.approx(0.9999)
    assert float(ellipse_regression_loss(pred, target, 1, rectify=False)) > 100 * float(
        ellipse_regression_loss(pred, target, 1))


def test_five_offsets_decode_with_zero_delta_s_as_eq6():
    ell = torch.tensor([[40.0, 50.0, 20.0, 11.0, 0.7]])
    squares = torch.tensor([[42.0, 47.0, 30.0]])
    five = encode_ellipses(ell, squares, use_scale=False)
    six = torch.cat([five[:, :4], torch.zeros(1, 1), five[:, 4:]], dim=1)
    assert torch.allclose(decode_ellipses(five, squares), ell, atol=1e-4)
    assert torch.allclose(decode_ellipses(six, squares), ell, atol=1e-4)


def test_five_offset_model_predicts_no_visibility_scale():
    torch.manual_seed(0)
    model = build_model(replace(FAST, visibility_scale=False, score_thresh=0.0)).eval()
    head_out = {}
    model.roi_heads.ellipse_head.register_forward_hook(lambda m, i, o: head_out.update(o))
    with torch.no_grad():
        model([torch.rand(3, 128, 128)])
    assert head_out["offsets"].shape[1] == 6  # the head keeps six outputs ...
    # ... and the model holds delta_s at zero (s' = 1) before decoding and in the loss
    image, target = draw_scene(0)
    model.train()
    losses = model([image], [target])
    assert bool(torch.isfinite(losses["loss_ellipse"]))


def test_resized_box_pools_the_box_not_the_square():
    feats = {"0": torch.arange(64.0).reshape(1, 1, 8, 8).repeat(1, 2, 1, 1)}
    box = [torch.tensor([[12.0, 2.0, 20.0, 30.0]])]  # a tall box on the stride-4 map of a 32x32 image
    sq = SquareRoIAlign(["0"], (4, 2), zero_padding=True, strides=[4], square=True)
    rb = SquareRoIAlign(["0"], (4, 2), zero_padding=True, strides=[4], square=False)
    (s4, _), squares = sq(feats, box, [(32, 32)])
    (r4, _), squares_r = rb(feats, box, [(32, 32)])
    assert torch.equal(squares, squares_r)  # the offsets' reference is the extended square either way
    assert not torch.allclose(s4, r4)
    assert bool((r4 != 0).all())  # no zero padding: the whole grid is the box
    assert bool((s4 == 0).any())  # the square is padded outside the box


def test_unknown_feature_region_is_refused():
    with pytest.raises(ValueError, match="feature_region"):
        ModelConfig(feature_region="circle")
    assert math.isfinite(ModelConfig().ellipse_loss_weight)
