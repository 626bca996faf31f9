"""Joint GTSAM refinement of ellipsoids: convergence, robustness, camera poses and covariances."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from quadric_slam.camera import Camera
from quadric_slam.ellipsoid import Ellipsoid
from quadric_slam.graph import EllipseObservation, refine_ellipsoids
from tests.quadric_slam.quadric_scene import cameras_around, grid_objects, noisy, perturbed, random_ellipsoid


def _scene(rng, objects: list[Ellipsoid], n_views: int, extent: float = 0.06):
    target = np.mean([o.center for o in objects], axis=0)
    cams = cameras_around(rng, target, n_views, extent=extent, clearance=(0.4, 1.5))
    named = {f"v{j}": c for j, c in enumerate(cams)}
    obs = [[EllipseObservation(name, o.project(c), None) for name, c in named.items()] for o in objects]
    return named, obs


def _max_center_error(a: list[Ellipsoid], b: list[Ellipsoid]) -> float:
    return max(float(np.linalg.norm(x.center - y.center)) for x, y in zip(a, b))


def _same_ellipsoid(a: Ellipsoid, b: Ellipsoid, tol: float) -> None:
    np.testing.assert_allclose(a.center, b.center, atol=tol)
    np.testing.assert_allclose(a.dual_quadric(), b.dual_quadric(), atol=tol)


def test_refinement_from_perturbed_start_recovers_the_exact_ellipsoids():
    rng = np.random.default_rng(10)
    objects = grid_objects(rng, 4)
    cams, obs = _scene(rng, objects, 5, extent=0.2)
    start = [perturbed(o, rng) for o in objects]
    res = refine_ellipsoids(start, obs, cams)
    assert res.final_error < 1e-12 < res.initial_error
    assert res.iterations >= 1
    for est, true in zip(res.ellipsoids, objects):
        _same_ellipsoid(est, true, 1e-7)
    assert max(res.reprojection_rms_px) < 1e-6
    for cov in res.covariances:
        assert cov.shape == (9, 9)
        np.testing.assert_allclose(cov, cov.T)
        assert np.linalg.eigvalsh(cov)[0] > 0
    assert all(np.array_equal(res.camera_to_world[k], c.camera_to_world) for k, c in cams.items())


def test_noisy_refinement_beats_the_perturbed_start_and_reports_rms():
    rng = np.random.default_rng(11)
    objects = [random_ellipsoid(rng, center_scale=0.0)]
    cams, obs = _scene(rng, objects, 8)
    for o in obs[0]:
        o.ellipse = noisy(o.ellipse, rng, 0.5)
    start = [perturbed(objects[0], rng, center_m=0.01)]
    res = refine_ellipsoids(start, obs, cams)
    assert _max_center_error(res.ellipsoids, objects) < 0.3 * _max_center_error(start, objects)
    assert 0.1 < res.reprojection_rms_px[0] < 3.0
    assert res.final_error < res.initial_error


def _outlier_setup(seed: int):
    rng = np.random.default_rng(seed)
    objects = [random_ellipsoid(rng, center_scale=0.0)]
    cams, obs = _scene(rng, objects, 6)
    for o in obs[0]:
        o.ellipse = noisy(o.ellipse, rng, 0.3)
    bad = obs[0][0].ellipse.copy()
    bad[:2] += [60.0, -40.0]  # a gross outlier: 72 px off
    bad[2:4] *= 1.6
    obs[0][0].ellipse = bad
    return objects, cams, obs, [perturbed(objects[0], rng, center_m=0.003, rot_rad=0.05, log_radius=0.05)]


def test_robust_kernel_bounds_a_gross_outlier():
    objects, cams, obs, start = _outlier_setup(12)
    plain = refine_ellipsoids(start, obs, cams, robust="none")
    huber = refine_ellipsoids(start, obs, cams, robust="huber")
    cauchy = refine_ellipsoids(start, obs, cams, robust="cauchy", robust_k=1.0)
    e_plain = _max_center_error(plain.ellipsoids, objects)
    e_huber = _max_center_error(huber.ellipsoids, objects)
    e_cauchy = _max_center_error(cauchy.ellipsoids, objects)
    assert e_huber < 0.5 * e_plain
    assert e_cauchy < 0.5 * e_plain
    assert e_cauchy < 0.002  # 2 mm with a 72 px outlier among 6 views


def test_sigma_downweights_a_detection():
    objects, cams, obs, start = _outlier_setup(13)
    plain = refine_ellipsoids(start, obs, cams, robust="none")
    obs[0][0].sigma = np.array([100.0, 100.0, 100.0, 100.0, 1.0])
    weighted = refine_ellipsoids(start, obs, cams, robust="none")
    assert _max_center_error(weighted.ellipsoids, objects) < 0.2 * _max_center_error(plain.ellipsoids, objects)


def test_covariance_scales_with_sigma_and_rotates_with_the_world():
    rng = np.random.default_rng(14)
    objects = [random_ellipsoid(rng, center_scale=0.0, radius_range=(0.02, 0.05))]
    cams, obs = _scene(rng, objects, 6)
    kw = dict(robust="none", log_radii_prior_sigma=None)
    c1 = refine_ellipsoids(objects, obs, cams, default_sigma_px=1.0, **kw).covariances[0]
    c2 = refine_ellipsoids(objects, obs, cams, default_sigma_px=2.0, **kw).covariances[0]
    np.testing.assert_allclose(c2, 4.0 * c1, rtol=1e-6, atol=1e-14)
    # rotate + translate the whole scene: position block rotates, body-frame blocks do not
    rw = Rotation.from_rotvec([0.3, -0.7, 1.1]).as_matrix()
    tw = np.array([0.5, -0.2, 0.1])
    moved = [Ellipsoid(rw @ objects[0].center + tw, objects[0].radii, rw @ objects[0].rotation)]
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rw, tw
    moved_cams = {k: Camera(c.K, c.width, c.height, m @ c.camera_to_world) for k, c in cams.items()}
    cm = refine_ellipsoids(moved, obs, moved_cams, default_sigma_px=1.0, **kw).covariances[0]
    scale = np.abs(c1).max()
    np.testing.assert_allclose(cm[:3, :3], rw @ c1[:3, :3] @ rw.T, atol=1e-6 * scale)
    np.testing.assert_allclose(cm[3:, 3:], c1[3:, 3:], atol=1e-6 * scale)
    np.testing.assert_allclose(cm[:3, 3:], rw @ c1[:3, 3:], atol=1e-6 * scale)
    # the position uncertainty is sub-millimetre to millimetre for 1 px noise at these distances
    assert 1e-5 < math.sqrt(np.trace(c1[:3, :3])) < 5e-3


def test_indeterminate_object_gets_no_covariance_and_others_still_do():
    rng = np.random.default_rng(15)
    objects = grid_objects(rng, 2, spacing=0.15)
    cams, obs = _scene(rng, objects, 5, extent=0.15)
    obs[1] = obs[1][:1]  # one detection: 5 residuals for 9 unknowns
    res = refine_ellipsoids(objects, obs, cams, log_radii_prior_sigma=None)
    assert res.covariances[1] is None
    assert res.covariances[0] is not None and np.linalg.eigvalsh(res.covariances[0])[0] > 0


def test_object_without_detections_is_returned_unchanged():
    rng = np.random.default_rng(16)
    objects = grid_objects(rng, 2, spacing=0.15)
    cams, obs = _scene(rng, objects, 4, extent=0.15)
    obs[1] = []
    res = refine_ellipsoids([perturbed(objects[0], rng), objects[1]], obs, cams)
    assert res.ellipsoids[1] is objects[1]
    assert res.covariances[1] is None and math.isnan(res.reprojection_rms_px[1])
    _same_ellipsoid(res.ellipsoids[0], objects[0], 1e-7)
    empty = refine_ellipsoids(objects, [[], []], cams)
    assert empty.iterations == 0 and empty.ellipsoids == objects


def test_two_views_with_the_radii_prior_stay_well_posed():
    rng = np.random.default_rng(17)
    objects = [random_ellipsoid(rng, center_scale=0.0)]
    cams, obs = _scene(rng, objects, 2)
    start = [perturbed(objects[0], rng, center_m=0.003, rot_rad=0.05, log_radius=0.05)]
    res = refine_ellipsoids(start, obs, cams)
    assert res.reprojection_rms_px[0] < 0.05  # members of the two-view family fit both views (the prior tugs a little)
    assert res.covariances[0] is not None
    assert _max_center_error(res.ellipsoids, objects) < 0.01


def test_refine_poses_pulls_perturbed_cameras_toward_the_truth():
    rng = np.random.default_rng(18)
    objects = grid_objects(rng, 8, spacing=0.12)
    cams, obs = _scene(rng, objects, 5, extent=0.2)
    # exact input: the refinement keeps everything where it is
    exact = refine_ellipsoids(objects, obs, cams, refine_poses=True)
    for k, c in cams.items():
        np.testing.assert_allclose(exact.camera_to_world[k], c.camera_to_world, atol=1e-8)
    # perturbed cameras (2 mrad, 3 mm), loose priors: the ellipses correct the relative poses
    bumped = {}
    for k, c in cams.items():
        d = np.eye(4)
        d[:3, :3] = Rotation.from_rotvec(rng.normal(scale=0.002, size=3)).as_matrix()
        d[:3, 3] = rng.normal(scale=0.003, size=3)
        bumped[k] = Camera(c.K, c.width, c.height, c.camera_to_world @ d)
    res = refine_ellipsoids(objects, obs, bumped, refine_poses=True, pose_prior_sigmas=(0.02, 0.03))
    fixed = refine_ellipsoids(objects, obs, bumped, refine_poses=False)

    def relative_rotation_err(c2w):  # the gauge (a common motion of everything) cancels out
        names = sorted(cams)
        err = 0.0
        for i, a in enumerate(names):
            for b in names[i + 1:]:
                rel = c2w[a][:3, :3].T @ c2w[b][:3, :3]
                true = cams[a].camera_to_world[:3, :3].T @ cams[b].camera_to_world[:3, :3]
                err += Rotation.from_matrix(rel.T @ true).magnitude()
        return err

    assert relative_rotation_err(res.camera_to_world) < 0.5 * relative_rotation_err(
        {k: c.camera_to_world for k, c in bumped.items()})
    assert np.mean(res.reprojection_rms_px) < 0.5 * np.mean(fixed.reprojection_rms_px)
    assert res.covariances[0].shape == (9, 9)


def test_input_checks():
    rng = np.random.default_rng(19)
    objects = [random_ellipsoid(rng, center_scale=0.0)]
    cams, obs = _scene(rng, objects, 3)
    with pytest.raises(ValueError, match="not in cameras"):
        refine_ellipsoids(objects, [[EllipseObservation("nope", obs[0][0].ellipse, None)]], cams)
    with pytest.raises(ValueError, match="observation lists"):
        refine_ellipsoids(objects, [], cams)


def test_improper_initial_rotation_is_the_same_ellipsoid():
    rng = np.random.default_rng(20)
    true = random_ellipsoid(rng, center_scale=0.0)
    cams, obs = _scene(rng, [true], 4)
    start = perturbed(true, rng, center_m=0.002, rot_rad=0.03, log_radius=0.03)
    mirrored = Ellipsoid(start.center, start.radii, start.rotation @ np.diag([1.0, -1.0, 1.0]))  # det -1, same set
    res = refine_ellipsoids([mirrored], obs, cams)
    assert np.linalg.det(res.ellipsoids[0].rotation) > 0
    _same_ellipsoid(res.ellipsoids[0], true, 1e-7)
