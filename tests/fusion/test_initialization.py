"""Closed-form dual-quadric initialisation (Rubino et al.): exactness, noise, two views, degeneracy."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from eval.fusion_scenes import make_scene
from fusion.initialization import (
    CameraStack,
    initialize_ellipsoid,
    MAX_LINEAR_ASPECT,
    initialize_ellipsoid_detailed,
    projection_maps,
    unvech_quadric,
    vech_quadric,
)
from quadric_slam.camera import Camera, look_at, triangulate_rays
from quadric_slam.ellipsoid import Ellipsoid
from quadric_slam.errors import GeometryError
from tests.quadric_slam.quadric_scene import K_DEFAULT, cameras_around, noisy, random_ellipsoid


def _normalised_q(e: Ellipsoid) -> np.ndarray:
    q = e.dual_quadric()
    return q / -q[3, 3]


def _in_front_of_all(e: Ellipsoid, cams: list[Camera]) -> bool:
    return all(e.min_depth(c) > 0 and not e.contains(c.center) for c in cams)


def test_projection_maps_are_the_map_vech_q_to_vech_pqp():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(4, 3, 4))
    q = rng.normal(size=(4, 4))
    q = q + q.T
    g = projection_maps(p)
    assert g.shape == (4, 6, 10)
    pqp = p @ q @ np.swapaxes(p, 1, 2)
    iu = np.triu_indices(3)
    np.testing.assert_allclose(np.einsum("nij,j->ni", g, vech_quadric(q)), pqp[:, iu[0], iu[1]], atol=1e-12)
    np.testing.assert_allclose(unvech_quadric(vech_quadric(q)), q)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_views=st.integers(3, 8))
def test_exact_projections_give_the_exact_ellipsoid(seed, n_views):
    rng = np.random.default_rng(seed)
    true = random_ellipsoid(rng)
    cams = cameras_around(rng, true.center, n_views)
    ellipses = np.stack([true.project(c) for c in cams])
    res = initialize_ellipsoid_detailed(cams, ellipses)
    assert res.method == "linear" and not res.clamped
    est = res.ellipsoid
    scale = true.radii.max()
    assert np.linalg.norm(est.center - true.center) < 1e-6 * scale
    np.testing.assert_allclose(np.sort(est.radii), np.sort(true.radii), rtol=1e-6)
    np.testing.assert_allclose(_normalised_q(est), _normalised_q(true), atol=1e-6 * np.abs(_normalised_q(true)).max())
    assert _in_front_of_all(est, cams)


def test_noisy_initialisation_is_close():
    center_err, radius_err = [], []
    for seed in range(20):
        rng = np.random.default_rng(100 + seed)
        true = random_ellipsoid(rng, radius_range=(0.03, 0.06))
        cams = cameras_around(rng, true.center, 6)
        ellipses = noisy(np.stack([true.project(c) for c in cams]), rng, 1.0)
        est = initialize_ellipsoid(cams, ellipses)
        assert _in_front_of_all(est, cams)
        center_err.append(np.linalg.norm(est.center - true.center))
        radius_err.append(np.abs(np.sort(est.radii) - np.sort(true.radii)).max() / true.radii.max())
    assert np.median(center_err) < 0.004 and max(center_err) < 0.015  # metres, objects 0.3-1.5 m away
    assert np.median(radius_err) < 0.1


def test_two_views_give_the_regularised_solution():
    errs, reproj = [], []
    for seed in range(10):
        rng = np.random.default_rng(200 + seed)
        true = random_ellipsoid(rng, radius_range=(0.03, 0.05))
        cams = cameras_around(rng, true.center, 2)
        ellipses = np.stack([true.project(c) for c in cams])
        est = initialize_ellipsoid(cams, ellipses)
        assert _in_front_of_all(est, cams)
        errs.append(np.linalg.norm(est.center - true.center))
        reproj.append(max(np.abs(est.project(c)[:4] - e[:4]).max() for c, e in zip(cams, ellipses)))
    # a member of the two-view family: (almost) reprojects onto both ellipses, centre near the truth
    assert np.median(reproj) < 0.5 and np.median(errs) < 0.002
    with pytest.raises(GeometryError, match="needs at least 3 views"):
        initialize_ellipsoid(cams, ellipses, allow_two_views=False)


def test_too_few_views_and_bad_shapes():
    rng = np.random.default_rng(1)
    true = random_ellipsoid(rng)
    cams = cameras_around(rng, true.center, 3)
    ellipses = np.stack([true.project(c) for c in cams])
    with pytest.raises(GeometryError, match="needs at least 2 views"):
        initialize_ellipsoid(cams[:1], ellipses[:1])
    with pytest.raises(ValueError, match="one ellipse per camera"):
        initialize_ellipsoid(cams, ellipses[:2])
    with pytest.raises(ValueError, match=r"shape \(N, 5\)"):
        initialize_ellipsoid(cams, ellipses[:, :4])


def test_cameras_on_one_ray_raise_geometry_error():
    true = Ellipsoid([0.0, 0.0, 0.0], [0.05, 0.04, 0.03], np.eye(3))
    direction = np.array([1.0, 0.4, 0.2]) / np.linalg.norm([1.0, 0.4, 0.2])
    cams = [Camera(K_DEFAULT, 640, 480, look_at(direction * d, [0.0, 0.0, 0.0])) for d in (0.4, 0.8, 1.3, 2.0)]
    ellipses = np.stack([true.project(c) for c in cams])
    with pytest.raises(GeometryError, match="degenerate geometry: all cameras lie on one ray through the object"):
        initialize_ellipsoid(cams, ellipses)


def test_rays_meeting_behind_the_cameras_raise_geometry_error():
    # two cameras looking away from each other, each seeing "an" ellipse at its image centre
    cams = [Camera(K_DEFAULT, 640, 480, look_at([0.0, 0.0, 0.0], [1.0, 0.1, 0.0])),
            Camera(K_DEFAULT, 640, 480, look_at([0.0, 0.5, 0.0], [1.0, 0.9, 0.0]))]
    ellipses = np.array([[319.5, 239.5, 30.0, 20.0, 0.1]] * 2)
    with pytest.raises(GeometryError, match="degenerate geometry: the viewing rays .* meet behind a camera"):
        initialize_ellipsoid(cams, ellipses)


def _random_unrelated_ellipses(rng: np.random.Generator, cams: list[Camera]) -> np.ndarray:
    return np.array([[rng.uniform(150, 490), rng.uniform(100, 380), rng.uniform(20, 300), rng.uniform(5, 20),
                      rng.uniform(-1.5, 1.5)] for _ in cams])


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_inconsistent_ellipses_still_give_a_valid_ellipsoid_or_a_geometry_error(seed):
    """Ellipses of different objects (a bad association): the result is still in front of every camera."""
    rng = np.random.default_rng(seed)
    objects = [random_ellipsoid(rng, center_scale=0.05) for _ in range(3)]
    cams = cameras_around(rng, np.zeros(3), 4, extent=0.25)
    ellipses = np.stack([objects[rng.integers(3)].project(c) for c in cams])
    ellipses[:, 2:4] *= rng.uniform(0.3, 3.0, size=(4, 2))
    try:
        res = initialize_ellipsoid_detailed(cams, ellipses)
    except GeometryError:
        return
    assert _in_front_of_all(res.ellipsoid, cams)
    assert np.all(res.ellipsoid.radii > 0)


def test_every_fallback_path_gives_an_ellipsoid_in_front_of_the_cameras():
    """Unrelated random ellipses seen by close cameras exercise the clamp, the shrink and the sphere fallback."""
    methods = set()
    for seed in range(250):
        rng = np.random.default_rng(seed)
        cams = cameras_around(rng, np.zeros(3), 3, extent=0.25, clearance=(0.1, 0.5))
        try:
            res = initialize_ellipsoid_detailed(cams, _random_unrelated_ellipses(rng, cams))
        except GeometryError:
            continue
        methods.add(res.method + ("+clamped" if res.clamped else ""))
        assert _in_front_of_all(res.ellipsoid, cams), (seed, res.method)
        assert np.all(res.ellipsoid.radii > 0)
        if res.method != "linear" and len(cams) > 2:  # ill-conditioned fits end plausible (regularised or sphere)
            assert res.ellipsoid.radii.max() <= MAX_LINEAR_ASPECT * res.ellipsoid.radii.min() and not res.clamped
    assert {"linear", "linear-regularised", "sphere-fallback"} <= methods


def test_triangulate_rays_meets_at_the_common_point():
    rng = np.random.default_rng(3)
    p = rng.normal(size=3)
    origins = rng.normal(size=(5, 3)) * 2
    d = p - origins
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    np.testing.assert_allclose(triangulate_rays(origins, d), p, atol=1e-12)


def test_camera_stack_depths_of_one_point_and_of_many_agree_with_the_poses():
    scene = make_scene(2, n_objects=4, n_views=3)
    cams = list(scene.cameras.values())
    stack = CameraStack.of(cams)
    points = np.stack([e.center for e in scene.ellipsoids])
    many = stack.depths(points)
    assert many.shape == (3, 4)
    for k, x in enumerate(points):
        np.testing.assert_allclose(stack.depths(x), many[:, k])
        # z of the point in each camera frame: world_to_camera = inverse of camera_to_world
        z = [np.linalg.inv(c.camera_to_world)[2] @ np.append(x, 1.0) for c in cams]
        np.testing.assert_allclose(many[:, k], z, atol=1e-12)
