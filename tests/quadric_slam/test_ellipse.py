"""Property tests for quadric_slam.ellipse: conic round trips, normalisation, angles, Eq. 4 bbox."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from quadric_slam.ellipse import (
    Ellipse,
    abs_angle_difference,
    angle_difference,
    box_extended_square_side,
    conic_to_ellipse,
    dual_conic_to_ellipse,
    ellipse_area,
    ellipse_bbox,
    ellipse_extended_square_side,
    ellipse_to_conic,
    ellipse_to_dual_conic,
    fit_ellipse_to_points,
    normalize_ellipses,
    sample_ellipse_points,
    wrap_angle_half_pi,
)
from quadric_slam.errors import GeometryError

from .strategies import ellipses

SETTINGS = settings(max_examples=60, deadline=None)


def assert_same_ellipse(got, want, rtol=1e-9):
    """Centre and axes to ``rtol * scale``; theta weighted by (a - b) (the boundary displacement it causes)."""
    got, want = np.asarray(got), np.asarray(want)
    scale = max(np.abs(want[:2]).max(), want[2], 1.0)
    np.testing.assert_allclose(got[:4], want[:4], rtol=0, atol=rtol * scale)
    assert (want[2] - want[3]) * abs_angle_difference(got[4], want[4]) <= rtol * scale
    assert -np.pi / 2 < got[4] <= np.pi / 2


@SETTINGS
@given(ellipses(), st.floats(-1e3, 1e3).filter(lambda s: abs(s) > 1e-3))
def test_ellipse_conic_round_trip(e, scale):
    conic = ellipse_to_conic(e)
    assert_same_ellipse(conic_to_ellipse(conic), e)
    assert_same_ellipse(conic_to_ellipse(scale * conic), e)  # any scale, either sign


@SETTINGS
@given(ellipses(), st.floats(-1e3, 1e3).filter(lambda s: abs(s) > 1e-3))
def test_ellipse_dual_conic_round_trip(e, scale):
    dual = ellipse_to_dual_conic(e)
    assert_same_ellipse(dual_conic_to_ellipse(dual), e)
    assert_same_ellipse(dual_conic_to_ellipse(scale * dual), e)


@SETTINGS
@given(ellipses())
def test_conic_and_dual_conic_are_inverse_and_boundary_is_zero(e):
    c, d = ellipse_to_conic(e), ellipse_to_dual_conic(e)
    prod = c @ d
    np.testing.assert_allclose(prod / prod[2, 2], np.eye(3), atol=1e-6)
    pts = sample_ellipse_points(e, 16)
    x = np.concatenate([pts, np.ones((16, 1))], axis=1)
    # x^T C x = (x-c)^T M^-1 (x-c) - 1: zero on the boundary, -1 at the centre
    np.testing.assert_allclose(np.einsum("ni,ij,nj->n", x, c, x), 0.0, atol=1e-6)
    center = np.array([e[0], e[1], 1.0])
    assert center @ c @ center == pytest.approx(-1.0, abs=1e-6)


def test_round_trip_is_vectorised():
    rng = np.random.default_rng(0)
    e = normalize_ellipses(np.column_stack([rng.uniform(-100, 100, (4, 3, 2)).reshape(-1, 2),
                                            rng.uniform(1, 50, (12, 2)), rng.uniform(-1.5, 1.5, 12)]).reshape(4, 3, 5))
    assert ellipse_to_conic(e).shape == (4, 3, 3, 3)
    back = dual_conic_to_ellipse(ellipse_to_dual_conic(e))
    np.testing.assert_allclose(back, e, atol=1e-9)
    np.testing.assert_allclose(conic_to_ellipse(ellipse_to_conic(e)), e, atol=1e-9)


@SETTINGS
@given(ellipses(), st.integers(-3, 3))
def test_normalize_swaps_axes_and_wraps_theta(e, turns):
    cx, cy, a, b, theta = e
    swapped = np.array([cx, cy, b, a, theta + np.pi / 2 + turns * np.pi])
    n = normalize_ellipses(swapped)
    assert n[2] >= n[3]
    assert -np.pi / 2 < n[4] <= np.pi / 2
    assert_same_ellipse(n, e, rtol=1e-12)
    # the same curve: identical conics
    np.testing.assert_allclose(ellipse_to_conic(n), ellipse_to_conic(swapped),
                               atol=1e-9 * max(1.0, np.abs(ellipse_to_conic(e)).max()))


def test_normalize_and_ellipse_class():
    e = Ellipse(1.0, 2.0, 3.0, 5.0, 0.25)
    assert (e.a, e.b) == (5.0, 3.0)
    assert e.theta == pytest.approx(0.25 + np.pi / 2 - np.pi)
    assert Ellipse(0, 0, 4, 2, np.pi).theta == pytest.approx(0.0, abs=1e-15)
    assert Ellipse(0, 0, 4, 2, -np.pi / 2).theta == pytest.approx(np.pi / 2)  # -pi/2 is outside (-pi/2, pi/2]
    assert e.area() == pytest.approx(np.pi * 15.0)
    np.testing.assert_allclose(Ellipse.from_conic(e.conic()).to_array(), e.to_array(), atol=1e-12)
    np.testing.assert_allclose(Ellipse.from_dual_conic(e.dual_conic()).to_array(), e.to_array(), atol=1e-12)
    with pytest.raises(GeometryError):
        Ellipse(0, 0, 0.0, 1.0, 0)
    with pytest.raises(GeometryError):
        Ellipse(0, 0, 2.0, -1.0, 0)
    with pytest.raises(GeometryError):
        normalize_ellipses([0, np.nan, 2, 1, 0])
    with pytest.raises(ValueError):
        normalize_ellipses([0, 0, 2, 1])


def test_not_an_ellipse_raises():
    hyperbola = np.diag([1.0, -1.0, -1.0])
    with pytest.raises(GeometryError):
        conic_to_ellipse(hyperbola)
    with pytest.raises(GeometryError):
        dual_conic_to_ellipse(hyperbola)
    imaginary = np.diag([1.0, 1.0, 1.0])  # x^2 + y^2 + 1 = 0
    with pytest.raises(GeometryError):
        conic_to_ellipse(imaginary)
    with pytest.raises(GeometryError):
        dual_conic_to_ellipse(imaginary)
    with pytest.raises(GeometryError):
        dual_conic_to_ellipse(np.diag([1.0, 1.0, 0.0]))


@SETTINGS
@given(st.floats(-10, 10), st.floats(-10, 10))
def test_angle_difference_is_modulo_pi(t1, t2):
    d = angle_difference(t1, t2)
    assert -np.pi / 2 < d <= np.pi / 2
    k = (t1 - t2 - d) / np.pi
    assert k == pytest.approx(round(k), abs=1e-9)
    assert abs_angle_difference(t1, t2) == pytest.approx(abs(d))
    assert abs_angle_difference(t1 + np.pi, t2) == pytest.approx(abs(d), abs=1e-9)
    assert -np.pi / 2 < wrap_angle_half_pi(t1) <= np.pi / 2


def test_angle_difference_known_values():
    assert angle_difference(np.deg2rad(85), np.deg2rad(-85)) == pytest.approx(np.deg2rad(-10))
    assert abs_angle_difference(0.0, np.pi) == pytest.approx(0.0, abs=1e-15)
    assert wrap_angle_half_pi(np.pi / 2) == pytest.approx(np.pi / 2)
    assert wrap_angle_half_pi(-np.pi / 2) == pytest.approx(np.pi / 2)


def analytic_extreme_points(e):
    """The four boundary points where u or v is extreme: dx/dt = 0 at t = atan2(-b sin, a cos) (+pi), etc."""
    cx, cy, a, b, th = e
    c, s = np.cos(th), np.sin(th)
    tu = np.arctan2(-b * s, a * c)
    tv = np.arctan2(b * c, a * s)
    t = np.array([tu, tu + np.pi, tv, tv + np.pi])
    u = cx + a * np.cos(t) * c - b * np.sin(t) * s
    v = cy + a * np.cos(t) * s + b * np.sin(t) * c
    return u, v


@SETTINGS
@given(ellipses())
def test_bbox_eq4_matches_boundary_extremes(e):
    box = ellipse_bbox(e)
    u, v = analytic_extreme_points(e)
    scale = max(np.abs(e[:2]).max(), e[2], 1.0)
    np.testing.assert_allclose(box, [min(u[:2]), min(v[2:]), max(u[:2]), max(v[2:])], atol=1e-9 * scale)
    pts = sample_ellipse_points(e, 4096)
    assert np.all(pts[:, 0] >= box[0] - 1e-9 * scale) and np.all(pts[:, 0] <= box[2] + 1e-9 * scale)
    assert np.all(pts[:, 1] >= box[1] - 1e-9 * scale) and np.all(pts[:, 1] <= box[3] + 1e-9 * scale)
    # dense sampling reaches the box to within the chord sagitta a (pi/n)^2 / 2
    tol = e[2] * (np.pi / 4096) ** 2
    np.testing.assert_allclose([pts[:, 0].min(), pts[:, 1].min(), pts[:, 0].max(), pts[:, 1].max()], box,
                               atol=tol + 1e-9 * scale)
    # E_l is the diagonal of the box of the axis-aligned ellipse (any theta)
    aligned = ellipse_bbox(np.array([0, 0, e[2], e[3], 0.0]))
    assert ellipse_extended_square_side(e) == pytest.approx(box_extended_square_side(aligned))


def test_box_extended_square_side():
    assert box_extended_square_side(np.array([0.0, 0.0, 3.0, 4.0])) == pytest.approx(5.0)
    assert ellipse_area(np.array([0, 0, 2.0, 3.0, 0])) == pytest.approx(6 * np.pi)


@SETTINGS
@given(ellipses(axis_min=2.0, max_ratio=20.0), st.integers(5, 64))
def test_fit_ellipse_to_points_is_exact(e, n):
    pts = sample_ellipse_points(e, n)
    assert_same_ellipse(fit_ellipse_to_points(pts), e, rtol=1e-7)


def test_fit_ellipse_to_points_batched_and_too_few_points():
    e = np.array([[10.0, 20.0, 8.0, 3.0, 0.3], [-5.0, 4.0, 30.0, 29.0, -1.2]])
    np.testing.assert_allclose(fit_ellipse_to_points(sample_ellipse_points(e, 32)), e, atol=1e-8)
    with pytest.raises(ValueError):
        fit_ellipse_to_points(sample_ellipse_points(e[0], 4))
