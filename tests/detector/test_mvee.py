"""Minimum-volume enclosing ellipse: enclosure, optimality, known answers, masks, degenerate input."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from detector.mvee import (
    ellipse_from_center_and_matrix,
    khachiyan_mvee,
    mask_boundary_centers,
    mask_to_ellipse,
    masks_to_ellipses,
    minimum_volume_enclosing_ellipse,
    minimum_volume_enclosing_ellipses,
)
from quadric_slam.ellipse import abs_angle_difference, ellipse_area, sample_ellipse_points
from quadric_slam.errors import GeometryError
from quadric_slam.iou import ellipse_iou, rasterize_ellipse


def _conic_values(ellipse: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(x'/a)^2 + (y'/b)^2 - 1 in the ellipse's frame for each point: <= 0 inside."""
    cx, cy, a, b, t = ellipse
    du, dv = points[:, 0] - cx, points[:, 1] - cy
    x = (du * np.cos(t) + dv * np.sin(t)) / a
    y = (dv * np.cos(t) - du * np.sin(t)) / b
    return x * x + y * y - 1.0


def test_points_on_an_ellipse_give_that_ellipse():
    truth = np.array([40.0, -12.0, 9.0, 4.0, 0.6])
    pts = sample_ellipse_points(truth, 40)
    est = minimum_volume_enclosing_ellipse(pts, tol=1e-7)
    np.testing.assert_allclose(est[:4], truth[:4], atol=1e-3)
    assert np.degrees(abs_angle_difference(est[4], truth[4])) < 0.01


def test_interior_points_do_not_change_the_ellipse():
    rng = np.random.default_rng(3)
    truth = np.array([5.0, 7.0, 20.0, 6.0, -1.1])
    boundary = sample_ellipse_points(truth, 24)
    # random points strictly inside (scaled boundary samples)
    inside = truth[:2] + (sample_ellipse_points(truth, 200) - truth[:2]) * rng.uniform(0, 0.95, (200, 1))
    est = minimum_volume_enclosing_ellipse(np.concatenate([inside, boundary]), tol=1e-7)
    np.testing.assert_allclose(est[:4], truth[:4], atol=1e-3)


def test_square_gives_its_circumcircle_and_rectangle_its_known_ellipse():
    square = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
    est = minimum_volume_enclosing_ellipse(square, tol=1e-8)
    np.testing.assert_allclose(est[:4], [1.0, 1.0, np.sqrt(2), np.sqrt(2)], atol=1e-4)
    # the MVEE of a w x h rectangle is axis-aligned with semi-axes (w, h) / sqrt(2)
    rect = np.array([[0.0, 0.0], [6.0, 0.0], [6.0, 2.0], [0.0, 2.0]])
    est = minimum_volume_enclosing_ellipse(rect, tol=1e-8)
    np.testing.assert_allclose(est[:4], [3.0, 1.0, 6 / np.sqrt(2), 2 / np.sqrt(2)], atol=1e-4)
    assert np.degrees(abs_angle_difference(est[4], 0.0)) < 0.01


def test_triangle_gives_the_steiner_circumellipse():
    # the MVEE of a triangle is its Steiner circumellipse: centre at the centroid,
    # area 4 pi / (3 sqrt 3) times the triangle's area
    tri = np.array([[0.0, 0.0], [10.0, 1.0], [3.0, 7.0]])
    est = minimum_volume_enclosing_ellipse(tri, tol=1e-9)
    np.testing.assert_allclose(est[:2], tri.mean(axis=0), atol=1e-4)
    (x1, y1), (x2, y2) = tri[1] - tri[0], tri[2] - tri[0]
    tri_area = 0.5 * abs(x1 * y2 - x2 * y1)
    np.testing.assert_allclose(ellipse_area(est), 4 * np.pi / (3 * np.sqrt(3)) * tri_area, rtol=1e-4)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(3, 60), spread=st.floats(0.1, 200.0))
def test_encloses_every_point_and_is_locally_minimal(seed, n, spread):
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(n, 2)) * spread * rng.uniform(0.2, 1.0, 2) + rng.uniform(-500, 500, 2)
    est = minimum_volume_enclosing_ellipse(pts)
    assert np.all(_conic_values(est, pts) <= 1e-9)
    # shrinking it by 1 % in area always leaves a point outside
    smaller = est.copy()
    smaller[2:4] *= np.sqrt(0.99)
    assert np.any(_conic_values(smaller, pts) > 0)


def test_batched_equals_one_by_one():
    rng = np.random.default_rng(1)
    sets = [rng.normal(size=(n, 2)) * rng.uniform(1, 30) for n in (3, 7, 50, 12)]
    batch = minimum_volume_enclosing_ellipses(sets, tol=1e-7)
    single = np.array([minimum_volume_enclosing_ellipse(s, tol=1e-7) for s in sets])
    np.testing.assert_allclose(batch[:, :4], single[:, :4], atol=1e-4)
    np.testing.assert_allclose(ellipse_iou(batch, single), 1.0, atol=1e-4)


def test_plain_khachiyan_reaches_the_same_ellipse():
    rng = np.random.default_rng(5)
    pts = rng.normal(size=(30, 2)) * [10.0, 3.0]
    e1 = minimum_volume_enclosing_ellipses([pts], tol=1e-5)
    c2, a2 = khachiyan_mvee(pts, tol=1e-4, away_steps=False, max_iterations=100_000)
    e2 = ellipse_from_center_and_matrix(c2, a2)[None]
    assert ellipse_iou(e1, e2)[0] > 0.999
    # both enclose everything, so the smaller-area one is the better optimum
    assert ellipse_area(e1)[0] <= ellipse_area(e2)[0] * (1 + 1e-4)


@pytest.mark.parametrize("points", [
    np.zeros((0, 2)),
    np.array([[1.0, 2.0]]),
    np.array([[1.0, 2.0], [3.0, 4.0]]),
    np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [5.0, 5.0]]),  # collinear
    np.array([[3.0, 3.0]] * 5),  # coincident
])
def test_degenerate_point_sets_raise_geometry_error(points):
    with pytest.raises(GeometryError):
        minimum_volume_enclosing_ellipse(points)


def test_non_finite_points_raise():
    with pytest.raises(GeometryError):
        minimum_volume_enclosing_ellipse(np.array([[0.0, 0.0], [1.0, np.nan], [2.0, 0.0]]))


@pytest.mark.parametrize("radius", [3.0, 7.5, 20.0, 45.0])
def test_rasterised_circle_gives_its_radius(radius):
    mask = rasterize_ellipse(np.array([60.2, 59.7, radius, radius, 0.0]), 128, 128)
    est = mask_to_ellipse(mask)
    assert abs(est[2] - radius) < 0.6 and abs(est[3] - radius) < 0.6
    np.testing.assert_allclose(est[:2], [60.2, 59.7], atol=0.3)


def test_rasterised_ellipses_are_recovered():
    rng = np.random.default_rng(0)
    truth, masks = [], []
    for _ in range(40):
        a = rng.uniform(10, 45)
        b = rng.uniform(0.25, 0.65) * a  # elongated: the angle is well defined
        e = np.array([64 + rng.uniform(-2, 2), 64 + rng.uniform(-2, 2), a, b, rng.uniform(-np.pi / 2, np.pi / 2)])
        truth.append(e)
        masks.append(rasterize_ellipse(e, 128, 128))
    truth = np.array(truth)
    est = masks_to_ellipses(np.array(masks))
    assert np.abs(est[:, :4] - truth[:, :4]).max() < 1.0
    assert abs(np.mean(est[:, 2:4] - truth[:, 2:4])) < 0.25  # no systematic bias
    assert np.degrees(abs_angle_difference(est[:, 4], truth[:, 4])).max() < 3.0
    assert ellipse_iou(est, truth).min() > 0.93


def test_mask_ellipse_encloses_the_pixel_centers():
    rng = np.random.default_rng(2)
    mask = np.zeros((40, 50), bool)
    mask[5:20, 10:30] = rng.uniform(size=(15, 20)) > 0.3
    est = mask_to_ellipse(mask)
    v, u = np.nonzero(mask)
    assert np.all(_conic_values(est, np.stack([u, v], 1).astype(float)) <= 1e-9)


def test_boundary_centers_are_the_outline():
    mask = np.zeros((6, 7), bool)
    mask[1:5, 2:6] = True  # a 4 x 4 block: 12 boundary pixels, 4 interior
    pts = mask_boundary_centers(mask)
    assert len(pts) == 12
    assert {(2.0, 1.0), (5.0, 4.0)} <= {tuple(p) for p in pts}
    assert (3.0, 2.0) not in {tuple(p) for p in pts}


def test_single_row_and_single_pixel_masks_use_pixel_squares():
    row = np.zeros((10, 20), bool)
    row[4, 3:13] = True  # 10 pixels in a row: their centres are collinear
    est = mask_to_ellipse(row)
    np.testing.assert_allclose(est[:2], [7.5, 4.0], atol=1e-3)
    assert est[2] > 5.0 and 0.5 <= est[3] < 1.0 and np.degrees(abs_angle_difference(est[4], 0.0)) < 0.1
    dot = np.zeros((5, 5), bool)
    dot[2, 3] = True
    est = mask_to_ellipse(dot)
    np.testing.assert_allclose(est[:4], [3.0, 2.0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-3)


def test_empty_mask_raises():
    with pytest.raises(GeometryError):
        mask_to_ellipse(np.zeros((8, 8), bool))
    with pytest.raises(GeometryError):
        masks_to_ellipses(np.zeros((2, 8, 8), bool))
