"""Ellipsoid projection ``C* = P Q* P^T`` against the exact projected rim (contour generator), and cameras."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from quadric_slam.camera import Camera, invert_rigid, is_rotation, look_at
from quadric_slam.ellipse import abs_angle_difference, ellipse_to_conic, fit_ellipse_to_points
from quadric_slam.ellipsoid import Ellipsoid, dual_quadric_from_parts, parts_from_dual_quadric, project_ellipsoids
from quadric_slam.errors import GeometryError

from .strategies import camera_looking_at, rotations, unit_vectors

SETTINGS = settings(max_examples=50, deadline=None)


def rim_points(ell: Ellipsoid, eye: np.ndarray, n: int = 48) -> np.ndarray:
    """Exact contour generator: points of the ellipsoid whose tangent plane contains the camera centre.

    In the unit-sphere frame (x = c + R diag(r) s) the camera is at o; the tangency points
    of the cone from o form the circle s . o = 1, |s| = 1: centre o/|o|^2, radius
    sqrt(1 - 1/|o|^2). The affine map back to the world keeps tangency.
    """
    o = (ell.rotation.T @ (eye - ell.center)) / ell.radii
    d = np.linalg.norm(o)
    axis = o / d
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)[:, None]
    s = axis / d + np.sqrt(1 - 1 / d**2) * (np.cos(t) * e1 + np.sin(t) * e2)
    return ell.center + (s * ell.radii) @ ell.rotation.T


@st.composite
def scenes(draw):
    """An ellipsoid near the origin and a look_at camera in front of it (clear of it by a margin)."""
    radii = np.array([draw(st.floats(0.05, 1.0)) for _ in range(3)])
    center = np.array([draw(st.floats(-0.5, 0.5)) for _ in range(3)])
    ell = Ellipsoid(center, radii, draw(rotations()))
    direction = draw(unit_vectors())
    distance = radii.max() * draw(st.floats(1.5, 12.0)) + 0.2
    offset = np.array([draw(st.floats(-0.2, 0.2)) for _ in range(3)]) * distance
    cam = camera_looking_at(center, direction, distance, focal=draw(st.floats(200.0, 1200.0)), offset=offset)
    return ell, cam


@SETTINGS
@given(scenes())
def test_projection_matches_fitted_rim(scene):
    ell, cam = scene
    assert ell.min_depth(cam) > 0  # the strategy keeps the camera clear of the ellipsoid
    got = ell.project(cam)
    rim = rim_points(ell, cam.center)
    assert np.all(cam.in_front(rim))
    px = cam.project(rim)
    fit = fit_ellipse_to_points(px)
    np.testing.assert_allclose(got[:4], fit[:4], atol=1e-6, rtol=1e-9)
    assert (got[2] - got[3]) * abs_angle_difference(got[4], fit[4]) <= 1e-6 + 1e-9 * got[2]
    # the surface projects inside (or on) the ellipse
    inside = cam.project(ell.surface_points(24, 12))
    x = np.concatenate([inside, np.ones((len(inside), 1))], axis=1)
    assert np.all(np.einsum("ni,ij,nj->n", x, ellipse_to_conic(got), x) <= 1e-6)
    # batched projection agrees
    np.testing.assert_allclose(project_ellipsoids([ell, ell], cam), np.stack([got, got]), atol=1e-9)


def test_projection_raises_inside_behind_and_straddling():
    k = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    cam = Camera(k, 640, 480, look_at([0, -5.0, 0], [0, 0, 0]))
    ok = Ellipsoid([0, 0, 0], [1.0, 0.5, 0.3], np.eye(3))
    ok.project(cam)
    inside = Ellipsoid([0, -5.0, 0], [0.5, 0.5, 0.5], np.eye(3))
    behind = Ellipsoid([0, -10.0, 0], [0.5, 0.5, 0.5], np.eye(3))
    straddling = Ellipsoid([0, -5.0, 0.0], [3.0, 0.2, 0.2], np.eye(3))  # crosses the camera plane beside the camera
    assert not straddling.contains(cam.center + np.array([0, 0, 0.5]))
    assert straddling.min_depth(cam) < 0
    for bad in (inside, behind, straddling):
        with pytest.raises(GeometryError):
            bad.project(cam)
        with pytest.raises(GeometryError):
            project_ellipsoids([ok, bad], cam)
    assert project_ellipsoids([], cam).shape == (0, 5)


def test_projection_known_sphere():
    # a sphere of radius r at distance d on the optical axis: a circle of radius f r / sqrt(d^2 - r^2)
    k = np.array([[800.0, 0, 100.0], [0, 800.0, 80.0], [0, 0, 1]])
    cam = Camera(k, 200, 160, np.eye(4))
    e = Ellipsoid([0, 0, 4.0], [1.0, 1.0, 1.0], np.eye(3)).project(cam)
    np.testing.assert_allclose(e[:4], [100.0, 80.0, 800 / np.sqrt(15), 800 / np.sqrt(15)], atol=1e-9)


@SETTINGS
@given(rotations(), st.lists(st.floats(0.05, 3.0), min_size=3, max_size=3),
       st.lists(st.floats(-5, 5), min_size=3, max_size=3), st.floats(-10, 10).filter(lambda s: abs(s) > 1e-3))
def test_dual_quadric_round_trip(rot, radii, center, scale):
    q = dual_quadric_from_parts(np.array(center), np.array(radii), rot)
    c, r, r_rot = parts_from_dual_quadric(scale * q)
    np.testing.assert_allclose(c, center, atol=1e-9)
    np.testing.assert_allclose(r, np.sort(radii)[::-1], rtol=1e-9)
    assert is_rotation(r_rot)
    np.testing.assert_allclose(dual_quadric_from_parts(c, r, r_rot), q, atol=1e-8 * max(1.0, np.abs(q).max()))
    assert np.allclose(Ellipsoid.from_dual_quadric(q).dual_quadric(), q, atol=1e-8 * max(1.0, np.abs(q).max()))


def test_camera_basics():
    c2w = look_at([1.0, 2.0, 3.0], [0.0, 0.0, 0.0])
    assert is_rotation(c2w[:3, :3])
    k = np.array([[400.0, 0, 50.0], [0, 410.0, 40.0], [0, 0, 1]])
    cam = Camera(k, 100, 80, c2w)
    np.testing.assert_allclose(cam.world_to_camera @ cam.camera_to_world, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(invert_rigid(invert_rigid(c2w)), c2w, atol=1e-12)
    # the target projects to the principal point, in front
    np.testing.assert_allclose(cam.project(np.zeros(3)), [50.0, 40.0], atol=1e-9)
    assert cam.in_front(np.zeros(3)) and not cam.in_front(np.array([2.0, 4.0, 6.0]))
    # OpenCV axes: with up = +z, image "down" (+v) points toward -z in the world
    below = cam.project(np.array([0.0, 0.0, -0.1]))
    assert below[1] > 40.0
    # P = K [R | t] projects like project()
    x = np.array([0.3, -0.2, 0.1, 1.0])
    h = cam.P @ x
    np.testing.assert_allclose(h[:2] / h[2], cam.project(x[:3]), atol=1e-9)
    # looking straight along `up` still gives a proper rotation
    assert is_rotation(look_at([0, 0, 5.0], [0, 0, 0])[:3, :3])
    # from_opengl: the OpenGL camera looks down its -z
    gl = np.eye(4)
    gl[:3, 3] = [0, 0, 5.0]
    cam_gl = Camera.from_opengl(k, 100, 80, gl)
    np.testing.assert_allclose(cam_gl.project(np.zeros(3)), [50.0, 40.0], atol=1e-9)
    assert cam_gl.in_front(np.zeros(3))
    assert cam_gl.project(np.array([0.0, 0.1, 0.0]))[1] < 40.0  # world +y is image up
    assert not is_rotation(np.diag([1.0, 1.0, -1.0]))
