"""The batched closed-form solve (``initialize_ellipsoids_common``, used by the track verification's first fits)
against the one-track solve on random inputs: the common path gives the same ellipsoid, every other path None."""
from __future__ import annotations

import numpy as np
import pytest

from fusion.initialization import CameraStack, initialize_ellipsoid_detailed, initialize_ellipsoids_common
from fusion.verification import TrackVerifier
from quadric_slam.errors import GeometryError
from tests.quadric_slam.quadric_scene import cameras_around, noisy, random_ellipsoid


def _tracks(rng: np.random.Generator, n_views: int, n_tracks: int):
    """One camera set around the origin; per track a random ellipsoid's noisy images, some of them of
    unrelated ellipses (bad associations that take the regularised, shrunk or sphere paths)."""
    cams = cameras_around(rng, np.zeros(3), n_views + 3, extent=0.25)
    views, ellipses = [], []
    for t in range(n_tracks):
        vs = np.sort(rng.choice(len(cams), n_views, replace=False))
        true = random_ellipsoid(rng, center_scale=0.05)
        e = np.stack([noisy(true.project(cams[v]), rng, 0.5 if t % 3 else 0.0) for v in vs])
        if t % 4 == 3:
            e[:, 2:4] *= rng.uniform(0.3, 3.0, size=(n_views, 2))
        views.append(vs)
        ellipses.append(e)
    return cams, np.array(views), np.stack(ellipses)


@pytest.mark.parametrize("seed,n_views", [(0, 3), (1, 4), (2, 6), (3, 10)])
def test_batched_solve_is_the_one_track_solve(seed, n_views):
    rng = np.random.default_rng(seed)
    cams, views, ellipses = _tracks(rng, n_views, 40)
    stack = CameraStack.of(cams)
    got = initialize_ellipsoids_common(stack, views, ellipses)
    common = 0
    for vs, e, g in zip(views, ellipses, got):
        try:
            ref = initialize_ellipsoid_detailed([cams[v] for v in vs], e, camera_stack=stack.take(vs))
        except GeometryError:
            assert g is None
            continue
        if ref.method != "linear" or ref.clamped:
            assert g is None, ref.method
            continue
        assert g is not None
        common += 1
        np.testing.assert_allclose(g.center, ref.ellipsoid.center, rtol=0, atol=1e-12)
        np.testing.assert_allclose(g.radii, ref.ellipsoid.radii, rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.abs(g.rotation), np.abs(ref.ellipsoid.rotation), rtol=0, atol=1e-9)
    assert common >= 10  # most tracks take the common path


def test_verifier_fit_all_is_fit_of_each_track():
    rng = np.random.default_rng(5)
    cams, views, ellipses = _tracks(rng, 4, 30)
    per_view = [np.zeros((0, 5)) for _ in cams]
    tracks = []
    for vs, e in zip(views, ellipses):
        track = {}
        for v, row in zip(vs.tolist(), e):
            track[v] = len(per_view[v])
            per_view[v] = np.vstack([per_view[v], row])
        tracks.append(track)
    tracks += [dict(list(tracks[0].items())[:2]), dict(list(tracks[1].items())[:3])]  # a 2-view and a 3-view track
    verifier = TrackVerifier(cams, per_view)
    for a, b in zip(verifier.fit_all(tracks), [verifier.fit(t) for t in tracks]):
        assert (a.ellipsoid is None) == (b.ellipsoid is None)
        assert a.misfit.keys() == b.misfit.keys()
        np.testing.assert_allclose(list(a.misfit.values()), list(b.misfit.values()), rtol=1e-9, atol=1e-12)
        assert a.cost == pytest.approx(b.cost, rel=1e-9, abs=1e-12)
        if a.ellipsoid is not None:
            np.testing.assert_allclose(a.ellipsoid.center, b.ellipsoid.center, rtol=0, atol=1e-12)
