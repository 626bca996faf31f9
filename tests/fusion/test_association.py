"""Cross-view association on synthetic clusters (fusion/association.py)."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fusion.association import (
    AssociationConfig,
    associate,
    center_rays,
    choose_view_pairs,
    project_spheres,
)
from quadric_slam.camera import triangulate_rays
from quadric_slam.ellipsoid import Ellipsoid, project_ellipsoids
from eval.fusion_scenes import make_scene


def _run(scene, with_ids=False, config=None):
    names = list(scene.cameras)
    ids = [np.where(scene.truth[n] >= 0, scene.truth[n], -1) for n in names] if with_ids else None
    return names, associate([scene.cameras[n] for n in names], [scene.ellipses[n] for n in names], ids, config)


def association_scores(scene, names, res) -> tuple[float, float]:
    """Pairwise precision / recall: over pairs of detections put in one track, the fraction that are one object."""
    tp = fp = 0
    for tr in res.tracks:
        labels = np.array([scene.truth[names[v]][d] for v, d in tr.items()])
        same = (labels[:, None] == labels[None, :]) & (labels[:, None] >= 0)
        iu = np.triu_indices(len(labels), 1)
        tp += int(same[iu].sum())
        fp += int((~same[iu]).sum())
    n_true_pairs = 0
    for k in range(len(scene.ellipsoids)):
        m = sum(int((scene.truth[n] == k).sum()) for n in names)
        n_true_pairs += m * (m - 1) // 2
    return tp / max(tp + fp, 1), tp / max(n_true_pairs, 1)


def _check_structure(scene, names, res):
    seen = set()
    for tr in res.tracks:
        for v, d in tr.items():
            assert 0 <= d < len(scene.ellipses[names[v]])
            assert (v, d) not in seen, "a detection used twice"
            seen.add((v, d))
    for v, d in res.unassigned:
        assert (v, d) not in seen
        seen.add((v, d))
    assert len(seen) == sum(len(scene.ellipses[n]) for n in names), "every detection is in a track or unassigned"
    assert len(res.unassigned_reason) == len(res.unassigned)


@pytest.mark.parametrize("seed,n_objects", [(0, 10), (1, 25), (2, 40)])
def test_exact_three_views_is_perfect(seed, n_objects):
    scene = make_scene(seed, n_objects=n_objects, n_views=3, width=640, height=480)
    names, res = _run(scene)
    _check_structure(scene, names, res)
    p, r = association_scores(scene, names, res)
    assert p == 1.0 and r == 1.0
    seen_in_all = [k for k in range(n_objects) if all((scene.truth[n] == k).any() for n in names)]
    groups = {frozenset(scene.truth[names[v]][d] for v, d in tr.items()) for tr in res.tracks}
    assert all(frozenset([k]) in groups for k in seen_in_all)
    # the sphere estimate is close to each object's centre
    for tr, c in zip(res.tracks, res.centers):
        k = scene.truth[names[next(iter(tr))]][tr[next(iter(tr))]]
        assert np.linalg.norm(c - scene.ellipsoids[k].center) < 0.5 * scene.ellipsoids[k].radii.min()


def test_noise_misses_and_false_positives_ten_views():
    ps, rs = [], []
    for seed in range(3):
        scene = make_scene(100 + seed, n_objects=25, n_views=10, width=640, height=480,
                           noise_px=1.0, miss_rate=0.1, false_rate=0.1)
        names, res = _run(scene)
        _check_structure(scene, names, res)
        p, r = association_scores(scene, names, res)
        ps.append(p)
        rs.append(r)
        # false positives end up unassigned (almost always)
        n_false = sum(int((scene.truth[n] < 0).sum()) for n in names)
        n_false_unassigned = sum(1 for v, d in res.unassigned if scene.truth[names[v]][d] < 0)
        assert n_false_unassigned >= 0.8 * n_false
    assert np.mean(ps) > 0.93 and np.mean(rs) > 0.93


def test_object_id_is_used_as_is():
    scene = make_scene(3, n_objects=8, n_views=3)
    names = list(scene.cameras)
    # deliberately wrong ids in view 2 (a rotation of the labels): association must follow them
    ids = [scene.truth[n].copy() for n in names]
    ids[2] = np.where(ids[2] >= 0, (ids[2] + 1) % 8, -1)
    res = associate([scene.cameras[n] for n in names], [scene.ellipses[n] for n in names], ids)
    assert res.track_ids == sorted(set(np.concatenate(ids)[np.concatenate(ids) >= 0].tolist()))
    for tid, tr in zip(res.track_ids, res.tracks):
        for v, d in tr.items():
            assert ids[v][d] == tid


def test_partial_visibility_single_view_objects_unassigned():
    scene = make_scene(4, n_objects=12, n_views=3)
    names = list(scene.cameras)
    # remove objects 0-2 from views 1 and 2 (seen in view 0 only) and 3-5 from view 2 (two views)
    for vi, drop in ((1, {0, 1, 2}), (2, {0, 1, 2, 3, 4, 5})):
        keep = ~np.isin(scene.truth[names[vi]], list(drop))
        scene.ellipses[names[vi]] = scene.ellipses[names[vi]][keep]
        scene.truth[names[vi]] = scene.truth[names[vi]][keep]
    names, res = _run(scene)
    _check_structure(scene, names, res)
    p, r = association_scores(scene, names, res)
    assert p == 1.0 and r == 1.0
    lone = {scene.truth[names[v]][d] for v, d in res.unassigned}
    assert lone == {0, 1, 2}
    two_view = [tr for tr in res.tracks if len(tr) == 2]
    assert {scene.truth[names[v]][d] for tr in two_view for v, d in tr.items()} == {3, 4, 5}


def test_empty_views_and_no_detections():
    scene = make_scene(5, n_objects=5, n_views=3)
    names = list(scene.cameras)
    cams = [scene.cameras[n] for n in names]
    res = associate(cams, [np.zeros((0, 5))] * 3)
    assert res.tracks == [] and res.unassigned == []
    res = associate(cams, [scene.ellipses[names[0]], np.zeros((0, 5)), np.zeros((0, 5))])
    assert res.tracks == [] and len(res.unassigned) == len(scene.ellipses[names[0]])


def test_many_views_uses_partner_pairs_and_still_associates():
    scene = make_scene(6, n_objects=15, n_views=14, width=640, height=480)
    names = list(scene.cameras)
    pairs = choose_view_pairs([scene.cameras[n] for n in names], AssociationConfig())
    assert len(pairs) < 14 * 13 // 2
    assert {v for p in pairs for v in p} == set(range(14))
    names, res = _run(scene)
    p, r = association_scores(scene, names, res)
    assert p == 1.0 and r > 0.99


@settings(max_examples=15, deadline=None)
@given(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.floats(0.8, 2.0), st.floats(0.01, 0.1))
def test_project_spheres_matches_project_ellipsoids(x, y, z, r):
    scene = make_scene(7, n_objects=2, n_views=1)
    cam = next(iter(scene.cameras.values()))
    center = cam.camera_to_world[:3, :3] @ np.array([x, y, z]) + cam.center
    pred, valid = project_spheres(cam, center[None], np.array([r]))
    assert valid[0]
    ref = project_ellipsoids([Ellipsoid(center, np.full(3, r), np.eye(3))], cam)
    assert np.allclose(pred[0, :4], ref[0, :4], atol=1e-6)


def test_triangulate_rays_recovers_point():
    scene = make_scene(8, n_objects=2, n_views=4)
    cams = list(scene.cameras.values())
    point = np.array([0.01, -0.02, 0.015])
    dirs = np.stack([center_rays(c, c.project(point)[None])[0] for c in cams])
    origins = np.stack([c.center for c in cams])
    assert np.allclose(triangulate_rays(origins[None], dirs[None])[0], point, atol=1e-9)
