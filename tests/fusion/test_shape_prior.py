"""The shape prior in the pipeline: a narrow-baseline object that used to collapse into a disc, modes and the flag."""
from __future__ import annotations

import numpy as np
import pytest

from fusion.pipeline import DEFAULT_SHAPE_PRIOR, localize_detections, parse_shape_prior
from quadric_slam.errors import InputError
from quadric_slam.graph import ShapePrior
from eval.fusion_scenes import make_scene


def _log_radii_sigma(obj) -> float:
    return float(np.sqrt(np.max(np.diag(obj.covariance)[6:])))


def test_narrow_baseline_object_keeps_a_sensible_ellipsoid_with_a_larger_covariance():
    """One fruit, three views in a 30 degree cone, 1 px noise: without the prior the refinement flattens it
    into a disc and it is dropped as implausible; with the default prior it stays near the true shape."""
    narrow = make_scene(0, n_objects=1, n_views=3, width=128, height=128, cone_deg=30, fruit=True, noise_px=1.0)
    dets = narrow.detections(with_object_id=True)
    free = localize_detections(narrow.cameras, dets, shape_prior=None)
    assert not free.objects and free.unlocalized[0].reason.startswith("implausible shape")
    res = localize_detections(narrow.cameras, dets)
    assert len(res.objects) == 1
    est, true = np.sort(res.objects[0].ellipsoid.radii), np.sort(narrow.ellipsoids[0].radii)
    assert np.all(np.abs(est / true - 1.0) < 0.15)
    assert np.linalg.norm(res.objects[0].ellipsoid.center - narrow.ellipsoids[0].center) < 0.01
    # the same fruit and framing over a 90 degree cone: well posed, so the prior stays off and the covariance is small
    wide = make_scene(0, n_objects=1, n_views=3, width=128, height=128, cone_deg=90, fruit=True, noise_px=1.0)
    wide_dets = wide.detections(with_object_id=True)
    res_wide = localize_detections(wide.cameras, wide_dets)
    free_wide = localize_detections(wide.cameras, wide_dets, shape_prior=None)
    np.testing.assert_allclose(res_wide.objects[0].ellipsoid.radii, free_wide.objects[0].ellipsoid.radii)
    assert _log_radii_sigma(res.objects[0]) > 3.0 * _log_radii_sigma(res_wide.objects[0])


def test_auto_mode_keeps_exact_ellipses_exact_and_always_mode_biases_a_little():
    scene = make_scene(2, n_objects=6, n_views=4, width=320, height=240)
    dets = scene.detections(with_object_id=True)
    auto = localize_detections(scene.cameras, dets)
    always = localize_detections(scene.cameras, dets, shape_prior_mode="always")
    errs = {}
    for name, res in (("auto", auto), ("always", always)):
        assert len(res.objects) == 6
        errs[name] = max(np.abs(np.sort(o.ellipsoid.radii) / np.sort(scene.ellipsoids[o.id].radii) - 1).max()
                         for o in res.objects)
    assert errs["auto"] < 1e-6
    assert 1e-6 < errs["always"] < 0.05  # small objects (about 10 px): the bias is visible
    with pytest.raises(ValueError):
        localize_detections(scene.cameras, dets, shape_prior_mode="sometimes")


def test_parse_shape_prior_forms_and_errors():
    assert parse_shape_prior("fruit") == DEFAULT_SHAPE_PRIOR
    assert parse_shape_prior("off") is None
    assert parse_shape_prior("0.03") == ShapePrior(radius_m=0.03)
    assert parse_shape_prior("radius=0.05, max_aspect=2") == ShapePrior(radius_m=0.05, max_aspect=2.0)
    for bad in ("radius=abc", "colour=red", "-1", "", "shape_sigma=0"):
        with pytest.raises(InputError):
            parse_shape_prior(bad)
