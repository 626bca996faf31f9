"""Ellipse offsets (Eq. 6-8, 10), sigma propagation, the zero-padding mask and the occlusion targets."""
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from detector.ellipse_coder import (angle_residual, boxes_to_squares, decode_ellipses, encode_ellipses,
                                    offset_sigmas_to_ellipse_sigmas, rectify_angle, visibility_scale)
from detector.ellipse_roi import (SquareRoIAlign, extended_square_boxes, visible_cell_mask,
                                  visible_ellipse_targets)
from quadric_slam.ellipse import ellipse_bbox
from quadric_slam.iou import rasterize_ellipse


def random_ellipses_and_visible_boxes(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalised ellipses and a random sub-box of each ellipse's bounding box (float64)."""
    g = np.random.default_rng(seed)
    a = g.uniform(3, 60, n)
    b = a * g.uniform(0.2, 1.0, n)
    e = np.stack([g.uniform(-50, 200, n), g.uniform(-50, 200, n), a, b, g.uniform(-math.pi / 2, math.pi / 2, n)], 1)
    e[0, 4] = math.pi / 2  # the closed end of the angle range
    bb = ellipse_bbox(e)
    fx = np.sort(g.uniform(0, 1, (n, 2)), 1)
    fy = np.sort(g.uniform(0, 1, (n, 2)), 1)
    fx[:, 1] = np.maximum(fx[:, 1], fx[:, 0] + 0.02)
    fy[:, 1] = np.maximum(fy[:, 1], fy[:, 0] + 0.02)
    w, h = bb[:, 2] - bb[:, 0], bb[:, 3] - bb[:, 1]
    boxes = np.stack([bb[:, 0] + fx[:, 0] * w, bb[:, 1] + fy[:, 0] * h, bb[:, 0] + fx[:, 1] * w,
                      bb[:, 1] + fy[:, 1] * h], 1)
    return torch.from_numpy(e), torch.from_numpy(boxes)


@pytest.mark.parametrize("use_scale", [True, False])
def test_offsets_decode_back_to_the_ellipse(use_scale):
    e, boxes = random_ellipses_and_visible_boxes(500)
    q = boxes_to_squares(boxes)
    d = encode_ellipses(e, q, use_scale=use_scale)
    assert d.shape == (500, 6 if use_scale else 5)
    back = decode_ellipses(d, q)
    torch.testing.assert_close(back, e, atol=1e-5, rtol=0)


def test_visibility_scale_is_q_over_e_l_and_at_most_one_for_visible_boxes():
    e, boxes = random_ellipses_and_visible_boxes(300, seed=1)
    q = boxes_to_squares(boxes)
    s = visibility_scale(q, e)
    e_l = 2 * torch.sqrt(e[:, 2] ** 2 + e[:, 3] ** 2)
    torch.testing.assert_close(s, q[:, 2] / e_l)
    assert bool((s > 0).all()) and bool((s <= 1 + 1e-9).all())
    # the whole bounding box as the visible box: s = 1 exactly, and delta_s = 0 (Eq. 7 = Eq. 6)
    whole = torch.from_numpy(ellipse_bbox(e.numpy()))
    d7 = encode_ellipses(e, boxes_to_squares(whole))
    torch.testing.assert_close(d7[:, 4], torch.zeros(300, dtype=torch.float64), atol=1e-12, rtol=0)
    d6 = encode_ellipses(e, boxes_to_squares(whole), use_scale=False)
    torch.testing.assert_close(torch.cat([d7[:, :4], d7[:, 5:]], 1), d6)


def test_eq7_targets_stay_bounded_as_the_visible_part_shrinks_unlike_eq6():
    e = torch.tensor([[60.0, 50.0, 30.0, 12.0, 0.4]], dtype=torch.float64)
    bb = torch.from_numpy(ellipse_bbox(e.numpy()))
    sides = torch.logspace(1, -3, 25, dtype=torch.float64)  # px, down to 0.001
    # a visible box shrinking toward a point on the ellipse's boundary (right end of the major axis)
    tip = e[0, :2] + e[0, 2] * torch.tensor([math.cos(0.4), math.sin(0.4)], dtype=torch.float64)
    boxes = torch.stack([tip[0] - sides, tip[1] - sides / 2, tip[0].expand(25), tip[1] + sides / 2], 1)
    assert bool((boxes[:, 0] >= bb[0, 0]).all())
    q = boxes_to_squares(boxes)
    d7 = encode_ellipses(e.expand(25, 5), q, use_scale=True)
    d6 = encode_ellipses(e.expand(25, 5), q, use_scale=False)
    # Eq. 7: |delta_x|, |delta_y| <= 1/2 (centre within E_l / 2), delta_a in [-log sqrt2, 0),
    # delta_b = log(b / sqrt(a^2 + b^2)), delta_s in (log 1/2, 0]
    assert float(d7[:, :2].abs().max()) <= 0.5
    assert float(d7[:, 2].min()) >= -math.log(math.sqrt(2)) - 1e-12 and float(d7[:, 2].max()) < 0
    torch.testing.assert_close(d7[:, 3], torch.full((25,), math.log(12 / math.hypot(30, 12)), dtype=torch.float64))
    assert float(d7[:, 4].min()) > math.log(0.5)
    assert float(d7.abs().max()) < 1.0
    # Eq. 6 diverges: the centre offset grows like 1/Q_l, the sizes like log(1/Q_l)
    assert float(d6[-1, :2].abs().max()) > 1e4
    assert float(d6[-1, 2]) > 10
    assert bool((d6[1:, 0].abs() > d6[:-1, 0].abs()).all())


def test_rho_treats_plus_and_minus_half_pi_as_equal():
    half = torch.tensor([0.5], dtype=torch.float64)  # delta_Theta = Theta / pi
    assert float(angle_residual(half, -half)) == pytest.approx(0.0, abs=1e-12)
    assert float(angle_residual(-half, half)) == pytest.approx(0.0, abs=1e-12)
    # near the critical angle the residual is the small way round: 89 deg vs -89 deg = 2 deg
    r = angle_residual(torch.tensor([89.0 / 180]), torch.tensor([-89.0 / 180]))
    assert float(r) * 180 == pytest.approx(-2.0, abs=1e-4)
    assert float(rectify_angle(torch.tensor(math.pi))) == pytest.approx(0.0, abs=1e-6)


@settings(max_examples=60, deadline=None)
@given(st.floats(-3, 3), st.floats(-0.5, 0.5), st.integers(-3, 3))
def test_rho_is_the_axis_angle_difference_modulo_pi(pred, target, k):
    r = float(angle_residual(torch.tensor(pred, dtype=torch.float64), torch.tensor(target, dtype=torch.float64)))
    r_shift = float(angle_residual(torch.tensor(pred + k, dtype=torch.float64),
                                   torch.tensor(target, dtype=torch.float64)))
    assert abs(r) <= 0.5 + 1e-12
    assert r == pytest.approx(r_shift, abs=1e-9) or abs(abs(r) - 0.5) < 1e-9
    # r and pred - target differ by an integer (an angle difference of a multiple of pi)
    diff = (pred - target) - r
    assert diff == pytest.approx(round(diff), abs=1e-9)


def test_sigmas_are_the_first_order_propagation_through_eq8():
    e, boxes = random_ellipses_and_visible_boxes(20, seed=3)
    q = boxes_to_squares(boxes)
    d = encode_ellipses(e, q)
    scales = torch.rand(20, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) * 0.1 + 0.01
    sig = offset_sigmas_to_ellipse_sigmas(d, scales, q)
    for i in range(20):
        jac = torch.autograd.functional.jacobian(lambda x: decode_ellipses(x[None], q[i:i + 1])[0], d[i])
        expected = torch.sqrt(((jac * (math.sqrt(2) * scales[i])[None, :]) ** 2).sum(1))
        torch.testing.assert_close(sig[i], expected, rtol=1e-6, atol=1e-9)


def test_zero_padding_mask_keeps_exactly_the_cells_the_box_touches():
    g = np.random.default_rng(4)
    e, boxes = random_ellipses_and_visible_boxes(40, seed=4)
    sq = extended_square_boxes(boxes)
    for n in (14, 7):
        mask = visible_cell_mask(boxes, sq, n).numpy()
        r = ((sq[:, 2] - sq[:, 0]) / n).numpy()
        for k in range(len(boxes)):
            x0, y0, x1, y1 = boxes[k].numpy()
            for i in range(n):
                for j in range(n):
                    cx0, cy0 = sq[k, 0].item() + j * r[k], sq[k, 1].item() + i * r[k]
                    # a cell is kept iff it overlaps the box with positive area
                    touches = (cx0 < x1 and cx0 + r[k] > x0) and (cy0 < y1 and cy0 + r[k] > y0)
                    assert mask[k, i, j] == touches, (n, k, i, j)
    # the box is centred in Q, so the kept cells are symmetric about the centre
    m = visible_cell_mask(boxes, sq, 14)
    assert bool((m == m.flip(1).flip(2)).all())
    del g


def test_square_roi_align_zeroes_features_outside_the_visible_box():
    torch.manual_seed(0)
    feats = {"0": torch.rand(1, 4, 32, 32) + 0.5}  # stride 4 on a 128x128 image, all positive
    boxes = [torch.tensor([[40.0, 50.0, 60.0, 58.0], [20.0, 30.0, 30.0, 60.0]])]  # squares inside the image
    pad = SquareRoIAlign(["0"], (14, 7), zero_padding=True, strides=[4])
    nopad = SquareRoIAlign(["0"], (14, 7), zero_padding=False, strides=[4])
    (f14, f7), sq = pad(feats, boxes, [(128, 128)])
    (g14, g7), _ = nopad(feats, boxes, [(128, 128)])
    for f, g, n in ((f14, g14, 14), (f7, g7, 7)):
        mask = visible_cell_mask(boxes[0], sq, n)[:, None].expand_as(f)
        assert bool((f[~mask] == 0).all())
        torch.testing.assert_close(f[mask], g[mask])
        assert bool((g > 0).all())
    # the maps are RoIAlign over Q at 14x14 (1 sample per bin) and 7x7 (2x2 samples per bin)
    from torchvision.ops import roi_align
    torch.testing.assert_close(g14, roi_align(feats["0"], [sq], 14, spatial_scale=0.25, sampling_ratio=1))
    torch.testing.assert_close(g7, roi_align(feats["0"], [sq], 7, spatial_scale=0.25, sampling_ratio=2),
                               atol=1e-5, rtol=0)


def test_occlusion_targets_are_the_ellipse_cropped_to_the_visible_box():
    n = 14
    # a square with unit cells whose centres fall on integer pixels 0..13
    sq = torch.tensor([[-0.5, -0.5, n - 0.5, n - 0.5]], dtype=torch.float64)
    e = torch.tensor([[6.3, 7.1, 6.0, 3.5, 0.7]], dtype=torch.float64)
    box = torch.tensor([[2.2, 3.0, 9.6, 12.0]], dtype=torch.float64)
    t = visible_ellipse_targets(e, box, sq, n)[0].numpy().astype(bool)
    ref = rasterize_ellipse(e[0].numpy(), n, n)
    u = np.arange(n)
    inside_box = ((u[None, :] >= 2.2) & (u[None, :] <= 9.6)) & ((u[:, None] >= 3.0) & (u[:, None] <= 12.0))
    assert (t == (ref & inside_box)).all()
    assert t.sum() > 10 and (ref & ~inside_box).sum() > 0
