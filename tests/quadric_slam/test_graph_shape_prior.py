"""The shape prior on the log-radii (quadric_slam/graph.py: ShapePrior)."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest

from quadric_slam.graph import EllipseObservation, ShapePrior, refine_ellipsoids
from tests.quadric_slam.quadric_scene import cameras_around, perturbed, random_ellipsoid


def test_covariance_splits_size_and_shape():
    prior = ShapePrior(radius_m=0.05, size_sigma=0.6, shape_sigma=0.2)
    cov = prior.covariance()
    mean_dir = np.ones(3) / 3.0
    assert mean_dir @ cov @ mean_dir == pytest.approx(0.36)  # var(mean log-radius) = size_sigma^2
    shape_dir = np.array([1.0, -1.0, 0.0]) / np.sqrt(2.0)
    assert shape_dir @ cov @ shape_dir == pytest.approx(0.04)  # shape subspace: shape_sigma^2
    perm = np.eye(3)[[2, 0, 1]]
    np.testing.assert_allclose(perm @ cov @ perm.T, cov)  # the radii's order does not matter
    np.testing.assert_allclose(prior.mean, np.log(0.05))


def test_factor_error_is_half_the_mahalanobis_distance():
    prior = ShapePrior()
    key = gtsam.symbol("r", 0)
    f = prior.factor(key)
    s = np.log(np.array([0.06, 0.03, 0.035]))
    values = gtsam.Values()
    values.insert(key, s)
    d = s - prior.mean
    assert f.error(values) == pytest.approx(0.5 * d @ np.linalg.solve(prior.covariance(), d))
    values.update(key, prior.mean)
    assert f.error(values) == pytest.approx(0.0, abs=1e-12)


def test_plausible_and_bad_parameters():
    prior = ShapePrior(max_aspect=3.0)
    assert prior.plausible([0.04, 0.03, 0.02]) and not prior.plausible([0.045, 0.03, 2.8e-8])
    with pytest.raises(ValueError):
        ShapePrior(radius_m=-1.0)
    with pytest.raises(ValueError):
        ShapePrior(max_aspect=0.5)


def _wide_exact(seed: int, n_views: int = 5):
    rng = np.random.default_rng(seed)
    obj = random_ellipsoid(rng, center_scale=0.0, radius_range=(0.03, 0.05))
    cams = {f"v{j}": c for j, c in enumerate(cameras_around(rng, obj.center, n_views, clearance=(0.4, 1.0)))}
    obs = [[EllipseObservation(n, obj.project(c)) for n, c in cams.items()]]
    return obj, cams, obs, [perturbed(obj, rng, center_m=0.002, rot_rad=0.03, log_radius=0.03)]


def test_prior_off_objects_stay_exact_and_prior_on_costs_little_with_wide_views():
    obj, cams, obs, start = _wide_exact(3)
    free = refine_ellipsoids(start, obs, cams, shape_prior=ShapePrior(), shape_prior_objects=[False])
    np.testing.assert_allclose(free.ellipsoids[0].dual_quadric(), obj.dual_quadric(), atol=1e-8)
    with_prior = refine_ellipsoids(start, obs, cams, shape_prior=ShapePrior())
    size_err = np.abs(np.sort(with_prior.ellipsoids[0].radii) / np.sort(obj.radii) - 1.0).mean()
    assert 0.0 < size_err < 0.002  # a bias, but a small one where five wide views fix the shape
    assert np.linalg.norm(with_prior.ellipsoids[0].center - obj.center) < 1e-5
    with pytest.raises(ValueError):
        refine_ellipsoids(start, obs, cams, shape_prior=ShapePrior(), shape_prior_objects=[True, False])
