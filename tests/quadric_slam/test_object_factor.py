"""The vectorised ellipse factor: agreement with the scalar projection, with per-detection factors, and the batch
cache."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative21, numericalDerivative22
from hypothesis import given, settings
from hypothesis import strategies as st

from quadric_slam.quadric_factor import (
    ObjectFactorBatch,
    ObjectObservations,
    make_noise_model,
    make_object_factor,
    make_quadric_factor,
    project_views,
    residual_sigmas,
    robust_weights,
)
from tests.quadric_slam.quadric_scene import cameras_around, random_ellipsoid
from tests.quadric_slam.scalar_factor_reference import project_to_residual_space as scalar_projection


def _pose_matrix(e) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = e.rotation, e.center
    return t


def _scene(seed: int, n_views: int = 6):
    rng = np.random.default_rng(seed)
    e = random_ellipsoid(rng)
    cams = cameras_around(rng, e.center, n_views)
    meas = np.stack([e.project(c) for c in cams]) + rng.normal(size=(n_views, 5)) * [3, 3, 1, 1, 0.02]
    meas[:, 2:4] = np.abs(meas[:, 2:4])
    sig = np.stack([residual_sigmas(m, [1.0, 2.0, 1.5, 1.0, 0.05]) for m in meas])
    return rng, e, cams, meas, sig


def _values(entries: dict[int, object]) -> gtsam.Values:
    v = gtsam.Values()
    for k, x in entries.items():
        v.insert(k, x)
    return v


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_project_views_matches_the_scalar_projection(seed):
    rng, e, cams, _, _ = _scene(seed, 5)
    behind = cams[0].camera_to_world.copy()
    behind[:3, 2] *= -1  # a camera looking away (then left-handed, but only to test the validity rule)
    behind[:3, 0] *= -1
    w2c = np.stack([c.world_to_camera for c in cams] + [np.linalg.inv(behind)])
    k_mat = np.stack([c.K for c in cams] + [cams[0].K])
    s = np.log(e.radii)
    out = project_views(_pose_matrix(e), s, w2c, k_mat, jacobians=True, camera_jacobian=True)
    for n in range(len(w2c)):
        ref = scalar_projection(_pose_matrix(e), s, w2c[n], k_mat[n], jacobians=True, camera_jacobian=True)
        assert out.valid[n] == (ref is not None)
        if ref is None:
            continue
        np.testing.assert_allclose(out.values[n], ref[0], rtol=1e-10, atol=1e-9)
        for a, b in zip((out.j_pose[n], out.j_log_radii[n], out.j_camera[n]), ref[1]):
            np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-8 * max(1.0, np.abs(b).max()))


def test_project_views_per_row_poses_and_numeric_jacobians():
    """One pose per row (the batch's use) gives each row's own projection; Jacobians match numeric ones."""
    rng, e, cams, _, _ = _scene(3, 4)
    others = [random_ellipsoid(rng) for _ in range(3)]
    poses = np.stack([_pose_matrix(e)] + [_pose_matrix(o) for o in others])
    logs = np.stack([np.log(e.radii)] + [np.log(o.radii) for o in others])
    w2c = np.stack([c.world_to_camera for c in cams])
    k_mat = np.stack([c.K for c in cams])
    rows = project_views(poses, logs, w2c, k_mat, jacobians=True)
    for n in range(4):
        one = project_views(poses[n], logs[n], w2c[n:n + 1], k_mat[n:n + 1], jacobians=True)
        np.testing.assert_allclose(rows.values[n], one.values[0], rtol=1e-12)
        np.testing.assert_allclose(rows.j_pose[n], one.j_pose[0], rtol=1e-12, atol=1e-12)
    x = gtsam.Pose3(gtsam.Rot3(e.rotation), e.center)

    def h(pose: gtsam.Pose3, log_r: np.ndarray) -> np.ndarray:
        return project_views(pose.matrix(), log_r, w2c, k_mat).values.reshape(-1)

    num_pose = numericalDerivative21(h, x, np.log(e.radii), 1e-6)
    num_rad = numericalDerivative22(h, x, np.log(e.radii), 1e-6)
    ana = project_views(_pose_matrix(e), np.log(e.radii), w2c, k_mat, jacobians=True)
    np.testing.assert_allclose(ana.j_pose.reshape(-1, 6), num_pose, atol=1e-6 * max(1.0, np.abs(num_pose).max()))
    np.testing.assert_allclose(ana.j_log_radii.reshape(-1, 3), num_rad, atol=1e-6 * max(1.0, np.abs(num_rad).max()))


@pytest.mark.parametrize("robust,k", [("huber", 1.345), ("cauchy", 1.0), ("none", 1.0)])
def test_robust_weights_are_gtsams(robust, k):
    e = np.array([0.0, 0.3, 1.0, 1.345, 2.0, 10.0, 1e6])
    sqrt_w, rho = robust_weights(e, robust, k)
    if robust == "none":
        np.testing.assert_allclose(rho, 0.5 * e * e)
        np.testing.assert_allclose(sqrt_w, 1.0)
        return
    est = (gtsam.noiseModel.mEstimator.Huber if robust == "huber" else gtsam.noiseModel.mEstimator.Cauchy).Create(k)
    np.testing.assert_allclose(rho, [est.loss(x) for x in e], rtol=1e-12)
    np.testing.assert_allclose(sqrt_w ** 2, [est.weight(x) for x in e], rtol=1e-12)


@pytest.mark.parametrize("robust", ["huber", "cauchy", "none"])
@pytest.mark.parametrize("variable_cameras", [False, True])
def test_object_factor_is_the_sum_of_detection_factors(robust, variable_cameras):
    """Same error and same linearised system (Hessian and gradient) as one robust factor per detection."""
    _, e, cams, meas, sig = _scene(0)
    entries = {1: gtsam.Pose3(gtsam.Rot3(e.rotation), e.center), 2: np.log(e.radii) * 1.05}
    entries.update({10 + j: gtsam.Pose3(c.camera_to_world) for j, c in enumerate(cams)})
    values = _values(entries)
    per_detection, stacked = gtsam.NonlinearFactorGraph(), gtsam.NonlinearFactorGraph()
    keys = [10 + j for j in range(len(cams))] if variable_cameras else None
    for j, (c, m, s) in enumerate(zip(cams, meas, sig)):
        per_detection.add(make_quadric_factor(1, 2, c, m, make_noise_model(s, robust, 1.0),
                                              camera_pose_key=keys[j] if keys else None))
    stacked.add(make_object_factor(1, 2, ObjectObservations.of(cams, meas, sig), robust, 1.0, camera_pose_keys=keys))
    for graph in (per_detection, stacked):
        for j, c in enumerate(cams):  # anchors the camera variables (and every key appears in both graphs)
            graph.add(gtsam.PriorFactorPose3(10 + j, gtsam.Pose3(c.camera_to_world),
                                             gtsam.noiseModel.Isotropic.Sigma(6, 0.01)))
    assert stacked.error(values) == pytest.approx(per_detection.error(values), rel=1e-12)
    h1, g1 = per_detection.linearize(values).hessian()
    h2, g2 = stacked.linearize(values).hessian()
    np.testing.assert_allclose(h2, h1, rtol=1e-10, atol=1e-10 * np.abs(h1).max())
    np.testing.assert_allclose(g2, g1, rtol=1e-10, atol=1e-10 * np.abs(g1).max())


def test_batch_factors_equal_their_own_object_factors_in_any_order_of_evaluation():
    """The batch's cache never hands an object a result computed for other values of its variables."""
    rng = np.random.default_rng(5)
    objs, keys, singles = [], [], []
    base = {}
    for i in range(4):
        _, e, cams, meas, sig = _scene(10 + i, 3 + i)
        obs = ObjectObservations.of(cams, meas, sig)
        objs.append(obs)
        keys.append((gtsam.symbol("q", i), gtsam.symbol("r", i)))
        singles.append(make_object_factor(*keys[-1], obs))
        base[keys[-1][0]] = gtsam.Pose3(gtsam.Rot3(e.rotation), e.center)
        base[keys[-1][1]] = np.log(e.radii)
    batch = ObjectFactorBatch(keys, objs).factors()
    moved = dict(base)
    moved[keys[2][0]] = base[keys[2][0]].compose(gtsam.Pose3(gtsam.Rot3.Rz(0.05), np.array([0.001, 0.0, 0.0])))
    moved[keys[0][1]] = base[keys[0][1]] + 0.02
    states = [_values(base), _values(moved)]
    for step in range(12):
        values = states[int(rng.integers(2))]
        i = int(rng.integers(4))
        if step % 2:
            assert batch[i].error(values) == pytest.approx(singles[i].error(values), rel=1e-12, abs=1e-15)
        else:
            a1, b1 = batch[i].linearize(values).jacobian()
            a2, b2 = singles[i].linearize(values).jacobian()
            np.testing.assert_allclose(a1, a2, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(b1, b2, rtol=1e-12, atol=1e-12)
