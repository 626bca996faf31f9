"""Size consistency: a two-view object much larger than the scene's objects seen in three or more views, and
not fitting its two detections exactly, is doubted (fusion/size_consistency.py, step 6 of the pipeline)."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from eval.fusion_scenes import make_scene
from fusion.pipeline import localize_detections
from fusion.size_consistency import MAX_TWO_VIEW_SIZE_RATIO, MIN_MISFIT_REL, oversized_two_view_objects
from quadric_slam.ellipsoid import Ellipsoid, project_ellipsoids
from quadric_slam.scene_io import Detection


def _sphere(radius: float, center=(0.0, 0.0, 0.0)) -> Ellipsoid:
    return Ellipsoid(np.asarray(center, float), np.full(3, radius), np.eye(3))


def test_only_large_inexact_two_view_objects_are_flagged():
    objs = [_sphere(0.04), _sphere(0.042), _sphere(0.038), _sphere(0.06), _sphere(0.06), _sphere(0.06), _sphere(0.043)]
    counts = [3, 3, 3, 2, 2, 3, 2]
    misfit = [0.1, 0.1, 0.1, 0.1, 0.0, 0.1, 0.1]
    flags, reference = oversized_two_view_objects(objs, counts, misfit)
    assert reference == pytest.approx(0.041)  # the median of the objects from >= 3 detections
    # large and inexact: flagged; large but exact (a real larger fruit seen cleanly): kept; large but seen in
    # three views: kept; two views at the scene's size: kept
    assert flags.tolist() == [False, False, False, True, False, False, False]
    assert 0.043 < MAX_TWO_VIEW_SIZE_RATIO * reference < 0.06 and MIN_MISFIT_REL < 0.1


def test_without_enough_well_seen_objects_nothing_is_flagged():
    flags, reference = oversized_two_view_objects([_sphere(0.04), _sphere(0.2)], [3, 2], [0.1, 0.1])
    assert reference is None and not flags.any()


def _scene_with_a_large_two_view_pair(misfit_px: float):
    """A cluster seen in three views (exact ellipses) and, away from it, a sphere 1.6 x the cluster's size whose
    ellipses are given in two views only, the second shifted by ``misfit_px`` (6 px, a third of its radius, leaves
    a reprojection RMS of 4 % of the radius)."""
    scene = make_scene(4, n_objects=5, n_views=3, width=320, height=240)
    names = list(scene.cameras)
    assert all(len(scene.ellipses[n]) == 5 for n in names)
    centers = np.array([o.center for o in scene.ellipsoids])
    r = float(np.median([np.mean(o.radii) for o in scene.ellipsoids]))
    spread = centers - centers.mean(0)
    away = centers.mean(0) + 2.5 * spread[np.argmax(np.linalg.norm(spread, axis=1))]
    big = _sphere(1.6 * r, away)
    dets = {n: [Detection(ellipse=e) for e in scene.ellipses[n]] for n in names}
    for k, n in enumerate(names[:2]):
        e = project_ellipsoids([big], scene.cameras[n])[0]
        assert 0 <= e[0] < 320 and 0 <= e[1] < 240
        e[0] += misfit_px * k
        dets[n].append(Detection(ellipse=e))
    return scene, dets, big


def _two_view_objects(result):
    return [o for o in result.objects if len(o.views) == 2]


def test_the_pipeline_drops_a_large_two_view_object_that_does_not_fit_and_says_why():
    scene, dets, big = _scene_with_a_large_two_view_pair(misfit_px=6.0)
    res = localize_detections(scene.cameras, dets)
    assert len([o for o in res.objects if len(o.views) == 3]) == 5
    assert not _two_view_objects(res)
    reasons = [u.reason for u in res.unlocalized if len(u.detections) == 2]
    assert len(reasons) == 1 and f"the limit is {MAX_TWO_VIEW_SIZE_RATIO:g}" in reasons[0]
    assert reasons[0].startswith("seen in 2 views, but ") and "x the size of the objects seen in 3" in reasons[0]
    # off: the same detections give the large object, near where it was placed
    kept = _two_view_objects(localize_detections(scene.cameras, dets, max_two_view_size_ratio=None))
    assert len(kept) == 1
    assert np.linalg.norm(kept[0].ellipsoid.center - big.center) < 0.5 * big.radii[0]


def test_a_large_object_that_fits_its_two_views_exactly_is_kept():
    scene, dets, big = _scene_with_a_large_two_view_pair(misfit_px=0.0)
    kept = _two_view_objects(localize_detections(scene.cameras, dets))
    assert len(kept) == 1
    assert np.linalg.norm(kept[0].ellipsoid.center - big.center) < 0.05 * big.radii[0]


def test_localize_flag_turns_the_check_off_and_refuses_a_ratio_under_one(tmp_path, capsys):
    from eval.fusion_scenes import write_scene
    from fusion.localize import main

    scene, dets, _ = _scene_with_a_large_two_view_pair(misfit_px=6.0)
    for n in scene.cameras:
        scene.ellipses[n] = np.array([d.ellipse for d in dets[n]])
        scene.truth[n] = np.arange(len(dets[n]))
    d = write_scene(scene, tmp_path / "scene", images="blank")
    base = ["--views", str(d), "--poses", str(d / "poses.json"), "--detections", str(d / "detections.json"), "--quiet"]

    def n_objects(out):
        return len(json.loads((out / "ellipsoids.json").read_text())["ellipsoids"])

    assert main([*base, "--out", str(tmp_path / "default")]) == 0
    assert n_objects(tmp_path / "default") == 5
    assert main([*base, "--out", str(tmp_path / "off"), "--two-view-size-ratio", "0"]) == 0
    assert n_objects(tmp_path / "off") == 6
    capsys.readouterr()
    assert main([*base, "--out", str(tmp_path / "bad"), "--two-view-size-ratio", "0.5"]) == 2
    assert "--two-view-size-ratio" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_a_ratio_under_one_is_refused():
    scene, dets, _ = _scene_with_a_large_two_view_pair(misfit_px=6.0)
    with pytest.raises(ValueError, match="max_two_view_size_ratio"):
        localize_detections(scene.cameras, dets, max_two_view_size_ratio=0.9)


def test_a_known_association_is_not_doubted():
    """With object ids on every detection the tracks are the caller's: the large pair stays an object."""
    scene, dets, _ = _scene_with_a_large_two_view_pair(misfit_px=6.0)
    known = {}
    for n, ds in dets.items():
        ids = list(scene.truth[n]) + [99]  # the cluster's own GT indices, then the large pair's id
        known[n] = [dataclasses.replace(d, object_id=int(i)) for d, i in zip(ds, ids)]
    res = localize_detections(scene.cameras, known)
    assert [o.id for o in _two_view_objects(res)] == [99]
