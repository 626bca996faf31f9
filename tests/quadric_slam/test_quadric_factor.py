"""The ellipse-reprojection factor: residual definition, smoothness, whitening and analytic Jacobians."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative31, numericalDerivative32, numericalDerivative33
from hypothesis import given, settings
from hypothesis import strategies as st

from quadric_slam.camera import Camera, look_at
from quadric_slam.ellipse import ellipse_shape_matrix
from quadric_slam.ellipsoid import Ellipsoid
from quadric_slam.quadric_factor import (
    INVALID_RESIDUAL_PX,
    ellipse_residual,
    make_noise_model,
    make_quadric_factor,
    measurement_vector,
    project_to_residual_space,
    residual_sigmas,
    sqrt_shape_matrix,
)
from tests.quadric_slam.quadric_scene import cameras_around, random_ellipsoid


def _pose(e: Ellipsoid) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3(e.rotation), e.center)


def _values(e: Ellipsoid, cam_pose: gtsam.Pose3 | None = None) -> gtsam.Values:
    v = gtsam.Values()
    v.insert(1, _pose(e))
    v.insert(2, np.log(e.radii))
    if cam_pose is not None:
        v.insert(3, cam_pose)
    return v


def test_projected_value_is_the_ellipse_of_the_dual_conic():
    rng = np.random.default_rng(0)
    for _ in range(10):
        e = random_ellipsoid(rng)
        cam = cameras_around(rng, e.center, 1)[0]
        t = _pose(e).matrix()
        value, _ = project_to_residual_space(t, np.log(e.radii), cam.world_to_camera, cam.K)
        np.testing.assert_allclose(value, measurement_vector(e.project(cam)), atol=1e-9)
        np.testing.assert_allclose(ellipse_residual(t, np.log(e.radii), cam, e.project(cam)), 0.0, atol=1e-9)


def test_sqrt_shape_squares_to_the_shape_matrix():
    rng = np.random.default_rng(1)
    e = np.stack([rng.uniform(0, 500, 200), rng.uniform(0, 500, 200), rng.uniform(5, 80, 200), rng.uniform(1, 5, 200),
                  rng.uniform(-np.pi / 2, np.pi / 2, 200)], axis=1)
    s = sqrt_shape_matrix(e)
    np.testing.assert_allclose(s @ s, ellipse_shape_matrix(e), rtol=1e-12, atol=1e-9)


def test_residual_is_continuous_across_half_pi_and_for_circles():
    eps = 1e-7
    a = measurement_vector([100.0, 50.0, 30.0, 10.0, np.pi / 2 - eps])
    b = measurement_vector([100.0, 50.0, 30.0, 10.0, -np.pi / 2 + eps])  # the same ellipse, theta wrapped
    assert np.abs(a - b).max() < 1e-4
    # a circle's theta means nothing: the measurement does not depend on it
    circles = np.stack([measurement_vector([10.0, 20.0, 15.0, 15.0, t]) for t in np.linspace(-1.5, 1.5, 7)])
    np.testing.assert_allclose(circles, np.broadcast_to(circles[0], circles.shape), atol=1e-12)
    # nearly-circular: a 90 degree turn of theta moves the residual by O(a - b), not O(a)
    d = (measurement_vector([10.0, 20.0, 15.0 + 1e-6, 15.0, 0.0])
         - measurement_vector([10.0, 20.0, 15.0 + 1e-6, 15.0, 1.5]))
    assert np.abs(d).max() < 1e-5


def test_residual_sigma_mapping():
    np.testing.assert_allclose(residual_sigmas([0, 0, 20, 10, 0], None, 2.5), np.full(5, 2.5))
    sig = residual_sigmas([0, 0, 20, 10, 0.3], [1.0, 2.0, 3.0, 4.0, 0.1], 1.0)
    shape = np.sqrt((9 + 16 + 2 * 10**2 * 0.01) / 3)
    np.testing.assert_allclose(sig, [1.0, 2.0, shape, shape, shape])
    # a circle's theta sigma has no effect on the shape entries
    np.testing.assert_allclose(residual_sigmas([0, 0, 10, 10, 0], [1, 1, 1, 1, 5.0], 1.0)[2:], np.sqrt(2 / 3))
    with pytest.raises(ValueError, match="sigma"):
        residual_sigmas([0, 0, 20, 10, 0], [1.0, 0.0, 1.0, 1.0, 0.1], 1.0)


def test_factor_error_scales_with_sigma_and_kernels():
    rng = np.random.default_rng(2)
    e = random_ellipsoid(rng)
    cam = cameras_around(rng, e.center, 1)[0]
    meas = e.project(cam) + np.array([3.0, -2.0, 1.0, 0.5, 0.0])
    v = _values(e)
    errs = {s: make_quadric_factor(1, 2, cam, meas, make_noise_model(np.full(5, s), "none")).error(v)
            for s in (1.0, 2.0)}
    assert errs[1.0] == pytest.approx(4.0 * errs[2.0], rel=1e-12)
    huber = make_quadric_factor(1, 2, cam, meas, make_noise_model(np.ones(5), "huber", 1.345)).error(v)
    cauchy = make_quadric_factor(1, 2, cam, meas, make_noise_model(np.ones(5), "cauchy", 1.0)).error(v)
    assert huber < errs[1.0] and cauchy < errs[1.0]
    with pytest.raises(ValueError, match="robust"):
        make_noise_model(np.ones(5), "tukeyish")


def test_invalid_state_gives_large_finite_residual_not_a_crash():
    rng = np.random.default_rng(3)
    e = random_ellipsoid(rng)
    cam = cameras_around(rng, e.center, 1)[0]
    meas = e.project(cam)
    behind = Ellipsoid(cam.center - 0.5 * (e.center - cam.center), e.radii, e.rotation)
    around = Ellipsoid(cam.center, e.radii, e.rotation)
    f = make_quadric_factor(1, 2, cam, meas, make_noise_model(np.ones(5), "none"))
    fc = make_quadric_factor(1, 2, cam, meas, make_noise_model(np.ones(5), "none"), camera_pose_key=3)
    for bad in (behind, around):
        np.testing.assert_allclose(f.unwhitenedError(_values(bad)), INVALID_RESIDUAL_PX)
        lin = f.linearize(_values(bad))
        assert np.all(lin.jacobian()[0] == 0)
        lin = fc.linearize(_values(bad, gtsam.Pose3(cam.camera_to_world)))
        assert np.all(lin.jacobian()[0] == 0)


def _numeric_jacobians(e: Ellipsoid, cam, cam_pose: gtsam.Pose3) -> tuple[np.ndarray, ...]:
    k = cam.K

    def h(pose: gtsam.Pose3, log_r: np.ndarray, c2w: gtsam.Pose3) -> np.ndarray:
        return project_to_residual_space(pose.matrix(), log_r, c2w.inverse().matrix(), k)[0]

    x, s = _pose(e), np.log(e.radii)
    return (numericalDerivative31(h, x, s, cam_pose, 1e-6), numericalDerivative32(h, x, s, cam_pose, 1e-6),
            numericalDerivative33(h, x, s, cam_pose, 1e-6))


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_analytic_jacobians_match_numeric(seed):
    rng = np.random.default_rng(seed)
    e = random_ellipsoid(rng)
    cam = cameras_around(rng, e.center, 1)[0]
    cam_pose = gtsam.Pose3(cam.camera_to_world)
    num = _numeric_jacobians(e, cam, cam_pose)
    _, ana = project_to_residual_space(_pose(e).matrix(), np.log(e.radii), cam.world_to_camera, cam.K, jacobians=True,
                                       camera_jacobian=True)
    for n, a in zip(num, ana):
        scale = max(1.0, np.abs(n).max())
        np.testing.assert_allclose(a, n, atol=1e-6 * scale)
    # through GTSAM itself: unit sigmas, no kernel -> the linearised A is the Jacobian, in key order
    meas = e.project(cam) + rng.normal(size=5) * [1, 1, 0.5, 0.5, 0.01]
    noise = make_noise_model(np.ones(5), "none")
    a_fixed, b_fixed = make_quadric_factor(1, 2, cam, meas, noise).linearize(_values(e)).jacobian()
    np.testing.assert_allclose(a_fixed, np.hstack(num[:2]), atol=1e-6 * max(1.0, np.abs(a_fixed).max()))
    a_cam, _ = make_quadric_factor(1, 2, cam, meas, noise, camera_pose_key=3).linearize(_values(e, cam_pose)).jacobian()
    np.testing.assert_allclose(a_cam, np.hstack(num), atol=1e-6 * max(1.0, np.abs(a_cam).max()))
    np.testing.assert_allclose(-b_fixed, measurement_vector(e.project(cam)) - measurement_vector(meas), atol=1e-8)


def test_jacobians_smooth_for_a_circle_image():
    """A sphere seen head-on projects to a circle: Jacobians stay finite and match numeric ones."""
    e = Ellipsoid([0.0, 0.0, 0.0], [0.04, 0.04, 0.04], np.eye(3))
    cam = Camera(np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]), 640, 480, look_at([0.0, -0.6, 0.0], [0, 0, 0]))
    proj = e.project(cam)
    assert abs(proj[2] - proj[3]) < 1e-9
    num = _numeric_jacobians(e, cam, gtsam.Pose3(cam.camera_to_world))
    _, ana = project_to_residual_space(_pose(e).matrix(), np.log(e.radii), cam.world_to_camera, cam.K, jacobians=True,
                                       camera_jacobian=True)
    for n, a in zip(num, ana):
        assert np.all(np.isfinite(a))
        np.testing.assert_allclose(a, n, atol=1e-6 * max(1.0, np.abs(n).max()))
