"""Negative evidence: a two-view object that projects, with nothing detected there, into other views is dropped."""
from __future__ import annotations

import numpy as np

from eval.fusion_scenes import make_scene
from fusion.initialization import CameraStack
from fusion.negative_evidence import MIN_UNEXPLAINED_MISSES, unexplained_misses
from fusion.pipeline import localize_detections
from quadric_slam.ellipsoid import Ellipsoid, project_ellipsoids
from quadric_slam.scene_io import Detection


def _one_object_scene(n_views: int = 5, cone_deg: float | None = None):
    """A one-object scene, its image names, camera stack and image sizes (every view sees the object)."""
    scene = make_scene(3, n_objects=1, n_views=n_views, width=320, height=240, cone_deg=cone_deg)
    names = list(scene.cameras)
    # every view sees the object (its centre is inside each image), as an exact ellipse
    assert all(len(scene.ellipses[n]) == 1 for n in names)
    cams = [scene.cameras[n] for n in names]
    return scene, names, CameraStack.of(cams), np.array([[c.width, c.height] for c in cams], float)


def test_unexplained_misses_counts_uncovered_views_only():
    scene, names, stack, sizes = _one_object_scene()
    cams = [scene.cameras[n] for n in names]
    obj = scene.ellipsoids[0]
    exact = [scene.ellipses[n] for n in names]
    # detected everywhere: nothing missing
    assert len(unexplained_misses(obj, stack, sizes, exact, {0, 1})) == 0
    # nothing detected in views 2-4: three misses, the two seen views never counted
    empty = [exact[0], exact[1]] + [np.zeros((0, 5))] * 3
    np.testing.assert_array_equal(unexplained_misses(obj, stack, sizes, empty, {0, 1}), [2, 3, 4])
    # a larger detection covering the object's place in view 2 (an occluder) explains that view
    cover = exact[2].copy()
    cover[:, 0] += 0.6 * cover[:, 2]
    cover[:, 2:4] *= 2.0
    np.testing.assert_array_equal(unexplained_misses(obj, stack, sizes, [exact[0], exact[1], cover] + empty[3:],
                                                     {0, 1}), [3, 4])
    # a small detection whose centre lies inside the object's image explains it too
    small = exact[3].copy()
    small[:, 2:4] *= 0.2
    np.testing.assert_array_equal(unexplained_misses(obj, stack, sizes, [exact[0], exact[1], cover, small, empty[4]],
                                                     {0, 1}), [4])
    # a detection elsewhere in the image does not
    far = exact[4].copy()
    far[:, 0] = (far[:, 0] + 150.0) % 320.0
    assert 4 in unexplained_misses(obj, stack, sizes, [exact[0], exact[1], cover, small, far], {0, 1})
    # an object behind a camera, or whose image centre is outside the image, is not a miss there
    behind = Ellipsoid(cams[4].center - 0.5 * (obj.center - cams[4].center), obj.radii, obj.rotation)
    assert 4 not in unexplained_misses(behind, stack, sizes, empty, {0, 1})


def test_pipeline_drops_a_two_view_object_missed_in_clear_view_and_keeps_others():
    scene, names, _, _ = _one_object_scene()
    dets = {n: [Detection(ellipse=scene.ellipses[n][0])] for n in names}
    two = {names[0]: dets[names[0]], names[1]: dets[names[1]]}
    res = localize_detections(scene.cameras, two)
    assert not res.objects
    reason = [u.reason for u in res.unlocalized if len(u.detections) == 2][0]
    assert reason.startswith("seen in 2 views, but not detected where it projects in 3 others")
    assert MIN_UNEXPLAINED_MISSES <= 3
    # off: the same detections give the object
    assert len(localize_detections(scene.cameras, two, min_unexplained_misses=None).objects) == 1
    # a 3-view setting: one other view, one miss (a detector missing a partly hidden fruit there): kept
    three_cams = {n: scene.cameras[n] for n in names[:3]}
    kept = localize_detections(three_cams, two)
    assert len(kept.objects) == 1 and len(kept.objects[0].views) == 2
    # three views: never doubted here (the track verification tests them)
    three = {n: dets[n] for n in names[:3]}
    assert len(localize_detections(scene.cameras, three).objects) == 1


def test_a_detection_of_an_object_wholly_behind_does_not_explain_a_miss():
    scene, names, stack, sizes = _one_object_scene()
    obj = scene.ellipsoids[0]
    exact = [scene.ellipses[n] for n in names]
    cover = [exact[0], exact[1]] + [e.copy() for e in exact[2:]]  # a detection in the object's place everywhere
    depth = stack.depths(obj.center)
    r = float(np.max(obj.radii))
    # the covering detections belong to no object, or to one in front: they explain every view
    assert len(unexplained_misses(obj, stack, sizes, cover, {0, 1})) == 0
    unowned = [np.full(len(e), np.nan) for e in cover]
    assert len(unexplained_misses(obj, stack, sizes, cover, {0, 1}, unowned)) == 0
    in_front = [np.full(len(e), d - 5 * r) for e, d in zip(cover, depth)]
    assert len(unexplained_misses(obj, stack, sizes, cover, {0, 1}, in_front)) == 0
    # touching (near side within the object's far side): may still hide it
    touching = [np.full(len(e), d + 0.5 * r) for e, d in zip(cover, depth)]
    assert len(unexplained_misses(obj, stack, sizes, cover, {0, 1}, touching)) == 0
    # wholly behind in views 2 and 4 only: those two become misses
    behind = [np.full(len(e), d - 5 * r) for e, d in zip(cover, depth)]
    behind[2][:] = depth[2] + 3 * r
    behind[4][:] = depth[4] + 3 * r
    np.testing.assert_array_equal(
        unexplained_misses(obj, stack, sizes, cover, {0, 1}, behind), [2, 4])


def test_pipeline_drops_a_two_view_object_in_front_of_fruit_detected_where_it_should_be_seen():
    # one object seen in 5 views over a 30 degree cone; a smaller one detected in only two of them lies wholly
    # in front of it, toward the cameras, so in the other three views it projects onto the first one's image
    scene, names, stack, sizes = _one_object_scene(cone_deg=30.0)
    back = scene.ellipsoids[0]
    toward = np.mean(stack.centers, axis=0) - back.center
    r = float(np.max(back.radii))
    front = Ellipsoid(back.center + 3.0 * r * toward / np.linalg.norm(toward), 0.5 * back.radii, back.rotation)
    dets = {n: [Detection(ellipse=scene.ellipses[n][0])] for n in names}
    for n in names[:2]:
        dets[n].append(Detection(ellipse=project_ellipsoids([front], scene.cameras[n])[0]))
    ellipses = [np.array([d.ellipse for d in dets[n]]) for n in names]
    # the back object's detection covers the front one's place in views 2-4 (the rule without depths keeps it) ...
    assert len(unexplained_misses(front, stack, sizes, ellipses, {0, 1})) == 0
    res = localize_detections(scene.cameras, dets)
    # ... but it lies wholly behind, so the front object is dropped and the back one kept
    assert len(res.objects) == 1 and len(res.objects[0].views) == 5
    assert any(u.reason.startswith("seen in 2 views, but not detected where it projects in 3 others")
               for u in res.unlocalized)
    assert len(localize_detections(scene.cameras, dets, min_unexplained_misses=None).objects) == 2
