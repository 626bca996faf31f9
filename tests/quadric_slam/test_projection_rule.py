"""The one projection and validity rule (quadric_slam/projection.py) and the one triangulation (camera.py)."""
from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from quadric_slam.camera import Camera, look_at, triangulate_rays
from quadric_slam.ellipse import ellipse_shape_matrix
from quadric_slam.ellipsoid import Ellipsoid, dual_quadric_from_parts
from quadric_slam.projection import dual_conic, dual_conic_of_spheres, image_parts, project_dual_quadrics, sqrt_shape

K = np.array([[500.0, 0.0, 320.0], [0.0, 480.0, 240.0], [0.0, 0.0, 1.0]])


def _camera(rng: np.random.Generator) -> Camera:
    eye = rng.normal(size=3)
    return Camera(K, 640, 480, look_at(eye, eye + rng.normal(size=3)))


def _ellipsoids(rng: np.random.Generator, n: int) -> list[Ellipsoid]:
    return [Ellipsoid(rng.normal(size=3), rng.uniform(0.05, 0.8, 3),
                      Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix())
            for _ in range(n)]


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_validity_rule_is_wholly_in_front_of_the_camera(seed):
    """valid <=> the ellipsoid's smallest camera depth is positive (then the camera centre is outside it)."""
    rng = np.random.default_rng(seed)
    cam = _camera(rng)
    ells = _ellipsoids(rng, 40)
    image = project_dual_quadrics(cam.P, np.stack([e.dual_quadric() for e in ells]))
    min_depth = np.array([e.min_depth(cam) for e in ells])
    clear = np.abs(min_depth) > 1e-9  # leave out rounding at the boundary
    np.testing.assert_array_equal(image.valid[clear], min_depth[clear] > 0)
    for e, ok in zip(ells, image.valid):
        if ok:
            assert not e.contains(cam.center)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_valid_images_are_the_projected_outlines(seed):
    """The read-back centre and shape are those of the ellipse ``Ellipsoid.project`` gives."""
    rng = np.random.default_rng(seed)
    cam = _camera(rng)
    ells = [e for e in _ellipsoids(rng, 30) if e.min_depth(cam) > 1e-3]
    if not ells:
        return
    image = project_dual_quadrics(cam.P, np.stack([e.dual_quadric() for e in ells]))
    assert image.valid.all()
    ref = np.stack([e.project(cam) for e in ells])
    np.testing.assert_allclose(image.center, ref[:, :2], rtol=1e-9, atol=1e-6)
    np.testing.assert_allclose(image.shape, ellipse_shape_matrix(ref), rtol=1e-7, atol=1e-6)
    s = sqrt_shape(image.shape)
    np.testing.assert_allclose(s @ s, image.shape, rtol=1e-10, atol=1e-8)


def test_batched_fast_path_and_spheres_agree_with_the_plain_product():
    rng = np.random.default_rng(4)
    cam = _camera(rng)
    q = np.stack([e.dual_quadric() for e in _ellipsoids(rng, 25)])
    c_fast, z_fast = dual_conic(cam.P, q)
    np.testing.assert_allclose(c_fast, cam.P @ q @ cam.P.T, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(z_fast, cam.to_camera(-q[:, :3, 3])[:, 2], rtol=1e-12, atol=1e-12)
    centers, radii = rng.normal(size=(25, 3)), rng.uniform(0.01, 0.5, 25)
    q_sph = dual_quadric_from_parts(centers, np.repeat(radii[:, None], 3, 1), np.eye(3))
    c_sph, z_sph = dual_conic_of_spheres(cam.P, centers, radii)
    c_ref, z_ref = dual_conic(cam.P, q_sph)
    np.testing.assert_allclose(c_sph, c_ref, rtol=1e-11, atol=1e-11)
    np.testing.assert_allclose(z_sph, z_ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(image_parts(c_sph, z_sph).valid, image_parts(c_ref, z_ref).valid)


def test_invalid_rows_hold_finite_placeholders():
    cam = Camera(K, 640, 480, np.eye(4))
    behind = Ellipsoid([0.0, 0.0, -2.0], [0.1, 0.1, 0.1], np.eye(3))
    around = Ellipsoid([0.0, 0.0, 0.05], [0.1, 0.2, 0.3], np.eye(3))
    image = project_dual_quadrics(cam.P, np.stack([behind.dual_quadric(), around.dual_quadric()]))
    assert not image.valid.any()
    assert np.all(np.isfinite(image.center)) and np.all(np.isfinite(image.shape))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), m=st.integers(2, 7))
def test_triangulate_rays_batched_matches_one_at_a_time(seed, m):
    rng = np.random.default_rng(seed)
    origins = rng.normal(size=(5, m, 3))
    d = rng.normal(size=(5, m, 3))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    w = rng.uniform(0.0, 2.0, size=(5, m))
    batched = triangulate_rays(origins, d, w)
    for h in range(5):
        proj = np.eye(3) - d[h, :, :, None] * d[h, :, None, :]
        a = (w[h, :, None, None] * proj).sum(0)
        b = np.einsum("m,mij,mj->i", w[h], proj, origins[h])
        np.testing.assert_allclose(batched[h], np.linalg.solve(a, b), rtol=1e-9, atol=1e-9)
