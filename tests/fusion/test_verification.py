"""Track verification with the full ellipsoid (fusion/verification.py) and weak detections in the association."""
from __future__ import annotations

import numpy as np
import pytest

from fusion.association import AssociationConfig, associate, weak_detections
from fusion.verification import (
    TrackVerifier,
    VerificationConfig,
    epipolar_tangency_discrepancy,
    member_residuals,
    tangency_passes,
)
from fusion.initialization import CameraStack
from eval.fusion_scenes import make_scene


def _lists(scene):
    names = list(scene.cameras)
    return names, [scene.cameras[n] for n in names], [scene.ellipses[n] for n in names]


def _true_tracks(scene, names) -> list[dict[int, int]]:
    tracks = []
    for k in range(len(scene.ellipsoids)):
        tr = {v: int(np.flatnonzero(scene.truth[n] == k)[0]) for v, n in enumerate(names)
              if (scene.truth[n] == k).any()}
        if len(tr) >= 2:
            tracks.append(tr)
    return tracks


def _pure(scene, names, tracks) -> bool:
    return all(len({int(scene.truth[names[v]][d]) for v, d in tr.items()}) == 1 for tr in tracks)


def _closest_pair_in_view(scene, names, tracks, view):
    """Two tracks whose detections in ``view`` are nearest each other (touching objects)."""
    have = [t for t, tr in enumerate(tracks) if view in tr]
    c = np.stack([scene.ellipses[names[view]][tracks[t][view], :2] for t in have])
    d = np.linalg.norm(c[:, None] - c[None], axis=-1) + np.eye(len(c)) * 1e9
    a, b = np.unravel_index(np.argmin(d), d.shape)
    return have[a], have[b]


def test_exact_ellipses_fit_their_ellipsoid_exactly():
    scene = make_scene(3, n_objects=6, n_views=4, width=128, height=128, cone_deg=40, fruit=True)
    names, cams, ells = _lists(scene)
    verifier = TrackVerifier(cams, ells)
    for tr in _true_tracks(scene, names):
        if len(tr) >= 3:
            fit = verifier.fit(tr)
            assert max(fit.misfit.values()) < 1e-6 and fit.cost < 1e-10


def test_swapped_members_of_two_touching_objects_are_swapped_back():
    scene = make_scene(7, n_objects=12, n_views=3, width=128, height=128, cone_deg=35, fruit=True)
    names, cams, ells = _lists(scene)
    truth_tracks = [t for t in _true_tracks(scene, names) if len(t) == 3]
    tracks = [dict(t) for t in truth_tracks]
    a, b = _closest_pair_in_view(scene, names, tracks, 1)
    tracks[a][1], tracks[b][1] = tracks[b][1], tracks[a][1]
    assert not _pure(scene, names, tracks)
    free = [np.ones(len(e), bool) for e in ells]
    fixed, ellipsoids = TrackVerifier(cams, ells).verify(tracks, free)
    assert sorted(map(sorted, (t.items() for t in fixed))) == sorted(map(sorted, (t.items() for t in truth_tracks)))
    assert all(e is not None for e in ellipsoids)


def test_a_foreign_member_is_replaced_by_the_free_true_detection_or_evicted():
    scene = make_scene(11, n_objects=8, n_views=6, width=320, height=240, cone_deg=45)
    names, cams, ells = _lists(scene)
    full = max(_true_tracks(scene, names), key=len)
    assert len(full) >= 5
    view = sorted(full)[1]
    e = ells[view]
    fake = e[full[view]].copy()
    fake[:2] += 0.5 * np.sqrt(fake[2] * fake[3])  # half a radius off: within the candidate radius, clearly wrong
    ells_fake = [x.copy() for x in ells]
    ells_fake[view] = np.vstack([e, fake])
    bad = dict(full)
    bad[view] = len(e)  # the fake detection instead of the true one
    free = [np.ones(len(x), bool) for x in ells_fake]
    fixed, _ = TrackVerifier(cams, ells_fake).verify([bad], free)
    assert fixed == [full]  # the true detection was free: it replaces the fake one
    far = e[full[view]].copy()
    far[:2] += 2.0 * np.sqrt(far[2] * far[3])  # two radii off, and the true detection missing: evicted
    ells_gone = [x.copy() for x in ells]
    ells_gone[view] = np.vstack([np.delete(e, full[view], axis=0), far])
    bad[view] = len(e) - 1
    fixed, _ = TrackVerifier(cams, ells_gone).verify([bad], [np.ones(len(x), bool) for x in ells_gone])
    assert fixed == [{v: d for v, d in bad.items() if v != view}]  # evicted


@pytest.mark.parametrize("seed", [7, 8, 9])
def test_a_three_view_track_loses_the_foreign_member_the_pairs_point_at(seed):
    """Object A missed in view 2, its track given neighbour B's detection there (B left with views 0 and 1): the
    pairwise tangency test drops B's detection from A's track; without the pruning it stays. The repair moves are
    off (``max_moves_per_track=0``) to test the pruning alone: with exact ellipses they may clear this case too,
    with a detector's noise they mostly do not (the validation figures of ``VerificationConfig.prune_misfit``)."""
    scene = make_scene(seed, n_objects=12, n_views=3, width=128, height=128, cone_deg=35, fruit=True)
    names, cams, ells = _lists(scene)
    truth_tracks = [t for t in _true_tracks(scene, names) if len(t) == 3]
    a, b = _closest_pair_in_view(scene, names, truth_tracks, 2)
    keep = np.arange(len(ells[2])) != truth_tracks[a][2]
    new_index = np.cumsum(keep) - 1  # detection indices of view 2 once A's is gone
    ells_missed = [ells[0], ells[1], ells[2][keep]]
    tracks = [{v: (int(new_index[d]) if v == 2 else d) for v, d in tr.items()} for tr in truth_tracks]
    foreign = {0: tracks[a][0], 1: tracks[a][1], 2: tracks[b].pop(2)}
    tracks[a] = foreign
    free = [np.ones(len(e), bool) for e in ells_missed]
    no_moves = VerificationConfig(max_moves_per_track=0)
    pruned, _ = TrackVerifier(cams, ells_missed, no_moves).verify([dict(t) for t in tracks], free)
    assert {0: foreign[0], 1: foreign[1]} in pruned and foreign not in pruned  # A from its own two views
    assert tracks[b] in pruned  # B from its two views
    assert sum(len(t) == 3 for t in pruned) == sum(len(t) == 3 for t in tracks) - 1  # no other track loses a view
    off = VerificationConfig(max_moves_per_track=0, prune_misfit=float("inf"))
    kept, _ = TrackVerifier(cams, ells_missed, off).verify([dict(t) for t in tracks], free)
    assert foreign in kept


def test_three_view_tracks_of_slightly_noisy_ellipses_keep_their_views():
    """Half a pixel of noise on every ellipse parameter: no true three-view track is pruned."""
    rng = np.random.default_rng(3)
    scene = make_scene(13, n_objects=12, n_views=3, width=512, height=512, cone_deg=40, fruit=True)
    names, cams, ells = _lists(scene)
    noisy = [e + np.c_[rng.normal(0, 0.5, (len(e), 4)), rng.normal(0, 0.01, len(e))] for e in ells]
    tracks = [t for t in _true_tracks(scene, names) if len(t) == 3]
    out, _ = TrackVerifier(cams, noisy).verify([dict(t) for t in tracks], [np.ones(len(e), bool) for e in noisy])
    assert sorted(map(sorted, (t.items() for t in out))) == sorted(map(sorted, (t.items() for t in tracks)))


def test_tracks_of_one_object_in_disjoint_views_are_merged():
    scene = make_scene(12, n_objects=5, n_views=6, width=320, height=240, cone_deg=45)
    names, cams, ells = _lists(scene)
    full = max(_true_tracks(scene, names), key=len)
    views = sorted(full)
    first = {v: full[v] for v in views[:3]}
    second = {v: full[v] for v in views[3:]}
    assert len(second) >= 3
    fixed, _ = TrackVerifier(cams, ells).verify([first, second], [np.ones(len(e), bool) for e in ells])
    assert fixed == [dict(sorted(full.items()))] or fixed == [full]


def test_epipolar_tangency_is_exact_for_one_ellipsoid_and_fails_for_a_neighbour():
    scene = make_scene(4, n_objects=10, n_views=2, width=320, height=240, cone_deg=40)
    names, cams, ells = _lists(scene)
    tracks = _true_tracks(scene, names)
    for tr in tracks:
        assert epipolar_tangency_discrepancy(cams[0], cams[1], ells[0][tr[0]], ells[1][tr[1]]) < 1e-6
    a, b = _closest_pair_in_view(scene, names, tracks, 1)
    wrong = [epipolar_tangency_discrepancy(cams[0], cams[1], ells[0][tracks[a][0]], ells[1][tracks[b][1]]),
             epipolar_tangency_discrepancy(cams[0], cams[1], ells[0][tracks[b][0]], ells[1][tracks[a][1]])]
    assert min(wrong) > 0.05  # swapped touching neighbours: their tangent epipolar planes differ
    exact = VerificationConfig(tangency_rel=0.01, tangency_tol_px=0.0)  # the gate exact ellipses allow
    assert all(tangency_passes(cams[0], cams[1], ells[0][tr[0]], ells[1][tr[1]], exact) for tr in tracks)
    assert not tangency_passes(cams[0], cams[1], ells[0][tracks[a][0]], ells[1][tracks[b][1]], exact)


def test_member_residuals_are_pixels_of_center_offset():
    scene = make_scene(5, n_objects=1, n_views=3, width=320, height=240, cone_deg=40)
    names, cams, ells = _lists(scene)
    e = np.stack([x[0] for x in ells])
    moved = e.copy()
    moved[:, 0] += 3.0
    stack = CameraStack.of(cams)
    np.testing.assert_allclose(member_residuals(stack.P, e, scene.ellipsoids[0]), 0.0, atol=1e-6)
    np.testing.assert_allclose(member_residuals(stack.P, moved, scene.ellipsoids[0]), 3.0, atol=1e-6)


@pytest.mark.parametrize("seed", [5000, 5007, 5011])
def test_narrow_baseline_exact_three_views_is_exact(seed):
    """Touching fruit, views in a 30-45 degree cone: every track is one object and every object is found."""
    rng = np.random.default_rng(seed)
    cone = float(rng.uniform(30.0, 45.0))
    scene = make_scene(seed, n_objects=int(rng.integers(8, 21)), n_views=3, width=128, height=128, cone_deg=cone,
                       fruit=True)
    names, cams, ells = _lists(scene)
    res = associate(cams, ells)
    assert _pure(scene, names, res.tracks)
    assert len(res.tracks) == len(_true_tracks(scene, names))
    assert all(e is not None for e, tr in zip(res.ellipsoids, res.tracks) if len(tr) >= 3)


def test_weak_detections_join_but_never_found_an_object():
    scene = make_scene(21, n_objects=6, n_views=3, width=320, height=240)
    names, cams, ells = _lists(scene)
    weak = [np.zeros(len(e), bool) for e in ells]
    only_weak = 0  # object 0: weak in every view -> unassigned
    joined = 1  # object 1: weak in one view -> still one track of three
    for v, n in enumerate(names):
        weak[v][scene.truth[n] == only_weak] = True
    weak[0][scene.truth[names[0]] == joined] = True
    res = associate(cams, ells, weak=weak)
    labels = [{int(scene.truth[names[v]][d]) for v, d in tr.items()} for tr in res.tracks]
    assert {only_weak} not in labels
    track_of_joined = [tr for tr, lab in zip(res.tracks, labels) if lab == {joined}]
    assert len(track_of_joined) == 1 and len(track_of_joined[0]) == 3
    reasons = [r for (v, d), r in zip(res.unassigned, res.unassigned_reason) if scene.truth[names[v]][d] == only_weak]
    assert len(reasons) == 3 and all("never founds" in r for r in reasons)


def test_weak_flags_from_score_and_sigma():
    cfg = AssociationConfig()
    e = np.array([[10, 10, 8, 8, 0], [10, 10, 8, 8, 0], [10, 10, 8, 8, 0], [10, 10, 8, 8, 0]], float)
    scores = np.array([0.9, cfg.seed_min_score / 2, np.nan, 0.9])
    sig = np.full((4, 5), np.nan)
    sig[3] = [4.0, 4.0, 1, 1, 0.1]  # centre sigma 4 px > 0.25 x 8 px
    np.testing.assert_array_equal(weak_detections(scores, sig, e, cfg), [False, True, False, True])


def test_one_strong_detection_founds_an_object_only_with_two_weak_ones_in_three_views():
    scene = make_scene(21, n_objects=6, n_views=3, width=320, height=240)
    names, cams, ells = _lists(scene)
    weak = [np.zeros(len(e), bool) for e in ells]
    three = 2  # object 2: strong in view 0 only, weak in views 1 and 2 -> one track of three
    two = 3  # object 3: strong in view 0, weak in view 1, not detected in view 2 -> no object
    for v in (1, 2):
        weak[v][scene.truth[names[v]] == three] = True
    weak[1][scene.truth[names[1]] == two] = True
    keep = scene.truth[names[2]] != two
    ells[2], weak[2] = ells[2][keep], weak[2][keep]
    truth2 = scene.truth[names[2]][keep]

    def labels_of(res):
        truth = [scene.truth[names[0]], scene.truth[names[1]], truth2]
        return [{int(truth[v][d]) for v, d in tr.items()} for tr in res.tracks]

    res = associate(cams, ells, weak=weak)
    labels = labels_of(res)
    assert [len(tr) for tr, lab in zip(res.tracks, labels) if lab == {three}] == [3]
    assert not any(two in lab for lab in labels)
    assert all(len(lab) == 1 for lab in labels)
    # without the last round (strong + weak seeds) the object of one strong detection is not found
    off = associate(cams, ells, weak=weak, config=AssociationConfig(weak_partner_seeds=False))
    assert not any(three in lab for lab in labels_of(off))
