"""The vectorised association steps agree with the scalar / lazy implementations they replaced."""
from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linear_sum_assignment

from fusion.association import (
    _assign_component,
    _available,
    _flat_used,
    _greedy_accept,
    _Hypotheses,
    ellipse_mean_radius,
    project_spheres,
    sphere_images,
)
from eval.fusion_scenes import make_scene
from tests.fusion import association_reference as reference


def _random_hypotheses(rng: np.random.Generator, h: int, v: int, k: int, n_det: int) -> _Hypotheses:
    """Candidates as ``_verify`` leaves them: distinct detections per (hypothesis, view), sorted by cost,
    -1 / inf after."""
    det = np.full((h, v, k), -1, np.int64)
    cost = np.full((h, v, k), np.inf)
    for i in range(h):
        for view in range(v):
            m = int(rng.integers(0, min(k, n_det) + 1))
            det[i, view, :m] = rng.choice(n_det, size=m, replace=False)
            cost[i, view, :m] = np.sort(rng.uniform(0.0, 0.45, m))
    return _Hypotheses(det, cost)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), h=st.integers(1, 60), v=st.integers(2, 6), n_det=st.integers(2, 12))
def test_greedy_matches_the_lazy_heap(seed, h, v, n_det):
    rng = np.random.default_rng(seed)
    hyp = _random_hypotheses(rng, h, v, 4, n_det)
    used = [rng.random(n_det) < 0.2 for _ in range(v)]
    used_ref = [u.copy() for u in used]
    tracks = _greedy_accept(hyp, used, 2)
    assert tracks == reference._greedy_accept(hyp, used_ref, 2)
    for a, b in zip(used, used_ref):
        np.testing.assert_array_equal(a, b)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_available_matches_the_reduction_form(seed):
    rng = np.random.default_rng(seed)
    hyp = _random_hypotheses(rng, 30, 5, 4, 9)
    used_flat, offsets = _flat_used([rng.random(9) < 0.4 for _ in range(5)])
    gdet = np.where(hyp.det >= 0, hyp.det + offsets[:5][None, :, None], -1)
    slot, best = _available(gdet, hyp.cost, used_flat)
    slot_ref, best_ref = reference._available(gdet, hyp.cost, used_flat)
    np.testing.assert_array_equal(slot, slot_ref)
    np.testing.assert_array_equal(best, best_ref)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), rows=st.integers(1, 5), cols=st.integers(1, 5))
def test_assign_component_matches_the_dense_hungarian(seed, rows, cols):
    rng = np.random.default_rng(seed)
    mask = rng.random((rows, cols)) < 0.6
    mask[0, 0] = True
    e_row, e_col = np.nonzero(mask)
    e_cost = rng.uniform(0.0, 0.5, len(e_row))
    r_ids, c_ids = np.sort(rng.choice(100, rows, replace=False)), np.sort(rng.choice(100, cols, replace=False))
    got = _assign_component(r_ids[e_row].tolist(), c_ids[e_col].tolist(), e_cost, 0.45)
    sub = np.full((rows, cols), 1e6)
    sub[e_row, e_col] = e_cost
    rr, cc = linear_sum_assignment(sub)
    assert got == [(int(r_ids[r]), int(c_ids[c])) for r, c in zip(rr, cc) if sub[r, c] < 0.45]


def test_sphere_images_are_the_projected_ellipses_centers_and_mean_radii():
    scene = make_scene(3, n_objects=5, n_views=2)
    cam = next(iter(scene.cameras.values()))
    rng = np.random.default_rng(0)
    centers = cam.center + (cam.camera_to_world[:3, :3] @ np.stack([rng.uniform(-0.2, 0.2, 50),
                                                                    rng.uniform(-0.2, 0.2, 50),
                                                                    rng.uniform(-0.1, 1.0, 50)])).T
    radii = rng.uniform(0.01, 0.08, 50)
    pred, valid = sphere_images(cam.P, centers, radii)
    ell, valid_ref = project_spheres(cam, centers, radii)
    np.testing.assert_array_equal(valid, valid_ref)
    assert (~valid).any() and valid.any()
    np.testing.assert_allclose(pred[valid, :2], ell[valid, :2], rtol=1e-10, atol=1e-8)
    np.testing.assert_allclose(pred[valid, 2], ellipse_mean_radius(ell[valid]), rtol=1e-8)
    assert np.all(np.isnan(pred[~valid]))
