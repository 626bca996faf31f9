"""Tests for quadric_slam.iou: exact (polygon) IoU against analytic values and pixel IoU; pixel convention."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from quadric_slam.iou import ellipse_iou, ellipse_iou_matrix, ellipse_mask_iou, mask_iou, rasterize_ellipse

from .strategies import ellipses

SETTINGS = settings(max_examples=40, deadline=None)


@SETTINGS
@given(ellipses(center=300.0, axis_min=1.0, axis_max=200.0, max_ratio=20.0),
       ellipses(center=300.0, axis_min=1.0, axis_max=200.0, max_ratio=20.0),
       st.floats(-1e4, 1e4), st.floats(-1e4, 1e4))
def test_iou_symmetric_bounded_translation_invariant(e1, e2, du, dv):
    iou = float(ellipse_iou(e1, e2))
    assert 0.0 <= iou <= 1.0
    assert float(ellipse_iou(e2, e1)) == pytest.approx(iou, abs=1e-9)
    shift = np.array([du, dv, 0.0, 0.0, 0.0])
    assert float(ellipse_iou(e1 + shift, e2 + shift)) == pytest.approx(iou, abs=1e-6)
    assert float(ellipse_iou(e1, e1)) == pytest.approx(1.0, abs=1e-9)


@SETTINGS
@given(ellipses(center=100.0, axis_min=1.0, axis_max=100.0))
def test_disjoint_ellipses_have_zero_iou(e):
    far = e + np.array([2.01 * e[2] + 1.0, 0.0, 0.0, 0.0, 0.0])
    assert float(ellipse_iou(e, far)) == 0.0
    # inside each other's bounding box but apart: thin ellipses along the diagonal, shifted across it
    a = np.array([0.0, 0.0, 100.0, 2.0, np.pi / 4])
    b = np.array([20.0, -20.0, 100.0, 2.0, np.pi / 4])
    assert float(ellipse_iou(a, b)) == 0.0


@pytest.mark.parametrize("r1,r2", [(1.0, 2.0), (3.0, 30.0), (50.0, 51.0), (0.7, 400.0)])
def test_concentric_circles_analytic(r1, r2):
    c = np.array([123.4, -56.7])
    e1 = np.array([*c, r1, r1, 0.0])
    e2 = np.array([*c, r2, r2, 0.3])
    assert float(ellipse_iou(e1, e2)) == pytest.approx((r1 / r2) ** 2, abs=1e-4)


def test_nested_ellipses_analytic():
    # an ellipse inside another: IoU is the area ratio
    outer = np.array([0.0, 0.0, 60.0, 30.0, 0.4])
    inner = np.array([3.0, 2.0, 20.0, 10.0, 1.1])
    assert float(ellipse_iou(outer, inner)) == pytest.approx((20 * 10) / (60 * 30), abs=1e-4)


@settings(max_examples=15, deadline=None)
@given(ellipses(center=40.0, axis_min=40.0, axis_max=110.0, max_ratio=2.5),
       ellipses(center=40.0, axis_min=40.0, axis_max=110.0, max_ratio=2.5))
def test_exact_iou_agrees_with_pixel_iou(e1, e2):
    offset = np.array([160.0, 160.0, 0, 0, 0])  # the whole ellipses lie in a 320 x 320 image
    pixel = ellipse_mask_iou(e1 + offset, e2 + offset, 320, 320)
    assert float(ellipse_iou(e1, e2)) == pytest.approx(pixel, abs=0.01)


def test_ellipses_outside_the_image():
    a = np.array([-500.0, -800.0, 60.0, 30.0, 0.2])
    b = np.array([-480.0, -790.0, 50.0, 40.0, -0.5])
    iou = float(ellipse_iou(a, b))
    assert 0.3 < iou < 1.0
    offset = np.array([700.0, 1000.0, 0, 0, 0])
    assert iou == pytest.approx(ellipse_mask_iou(a + offset, b + offset, 1400, 1400), abs=0.01)
    # a partly visible ellipse is rasterised with its outside cut off
    m = rasterize_ellipse(np.array([-10.0, 50.0, 40.0, 20.0, 0.0]), 100, 100)
    assert m[:, :31].any() and not m[:, 31:].any()
    assert not rasterize_ellipse(a, 100, 100).any()
    assert ellipse_mask_iou(a, b, 100, 100) == 0.0  # both wholly outside: empty masks


def test_iou_matrix_matches_paired():
    rng = np.random.default_rng(3)
    a = np.column_stack([rng.uniform(0, 100, (5, 2)), rng.uniform(10, 40, 5), rng.uniform(2, 10, 5),
                         rng.uniform(-1.5, 1.5, 5)])
    b = np.column_stack([rng.uniform(0, 100, (4, 2)), rng.uniform(10, 40, 4), rng.uniform(2, 10, 4),
                         rng.uniform(-1.5, 1.5, 4)])
    m = ellipse_iou_matrix(a, b)
    assert m.shape == (5, 4)
    paired = ellipse_iou(a[:, None, :], b[None, :, :])
    np.testing.assert_allclose(m, paired, atol=1e-12)
    assert (m > 0).any()
    assert ellipse_iou_matrix(a, np.zeros((0, 5))).shape == (5, 0)


def test_rasterize_pixel_convention():
    # pixel centres at integer (u, v): a circle of radius 0.5 at (10, 10) covers pixel (10, 10) only
    m = rasterize_ellipse(np.array([10.0, 10.0, 0.5, 0.5, 0.0]), 20, 20)
    assert m.shape == (20, 20)
    assert m[10, 10] and m.sum() == 1
    for v, u in [(9, 10), (11, 10), (10, 9), (10, 11)]:
        assert not m[v, u]
    # on-boundary rule: a pixel centre exactly on the ellipse counts as inside (radius 1: the 4-neighbours)
    m1 = rasterize_ellipse(np.array([10.0, 10.0, 1.0, 1.0, 0.0]), 20, 20)
    assert m1.sum() == 5 and m1[9, 10] and m1[11, 10] and m1[10, 9] and m1[10, 11] and not m1[9, 9]
    # row index is v, column index is u: a horizontal ellipse spreads along columns
    m2 = rasterize_ellipse(np.array([10.0, 5.0, 4.2, 1.2, 0.0]), 20, 20)
    assert m2[5, 6:15].all() and not m2[5, 5] and not m2[5, 15]
    assert m2[:, 10].sum() == 3
    # theta positive toward +v: at theta = +45 deg the major axis runs toward increasing u and v
    m3 = rasterize_ellipse(np.array([10.0, 10.0, 6.0, 1.0, np.pi / 4]), 20, 20)
    assert m3[14, 14] and not m3[6, 14]


def test_mask_iou():
    a = np.zeros((4, 4), bool)
    b = np.zeros((4, 4), bool)
    assert mask_iou(a, b) == 0.0
    a[:2] = True
    b[1:3] = True
    assert mask_iou(a, b) == pytest.approx(4 / 12)
