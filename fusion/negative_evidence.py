"""Negative evidence: the views where an object should have been detected and nothing was.

With only two views, any two ellipses that pass the association's epipolar-tangency and size gates
fit some ellipsoid exactly, so two false detections can make a two-view object that nothing
geometric in those two views can refute (``scripts/eval_fusion.py``, the 10-view sets with 10 % false
detections). The other views can: a real object that projects into a view, wholly in front of the
camera and with its image centre inside the image, is there either detected or hidden, and what
hides a fruit is mostly another fruit, which is detected in its place. A view is an **unexplained
miss** of an object when the object's image centre lies in the image and no detection of that view
covers its place: no detection's ellipse contains the object's image centre and no detection's centre
lies inside the object's image. A detection of another localized object that lies **wholly behind** the
object in that view (its bounding sphere's near side beyond the object's far side) does not cover it:
what is behind cannot hide it, and a real object in front of something detected would be seen itself.

:func:`fusion.pipeline.localize_detections` drops a two-view object with at least
``MIN_UNEXPLAINED_MISSES`` of them. With a detector's recall ``r`` in clear view, a real object is
missed twice in clear view with probability about ``(1 - r)^2`` (0.1 at ``r = 0.7``); two false
detections that happen to fit are missed wherever their ellipsoid lands. One unexplained miss is
not enough: in a 3-view setting a two-view object has only one other view, and a detector missing a
partly hidden fruit there is common. Objects seen in three or more views are never dropped here
(three ellipses of different things rarely fit one ellipsoid; the track verification tests them).
Leaves hide fruit without a detection in their place, which this test cannot see; that is why it
needs two such views and only doubts two-view objects. Measured in ``results/fusion_eval.md``.

Units: pixels; the cameras' ``P = K [R | t]``.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from quadric_slam.ellipse import ellipse_shape_matrix
from quadric_slam.ellipsoid import Ellipsoid
from quadric_slam.projection import project_dual_quadrics

from .initialization import CameraStack

MIN_UNEXPLAINED_MISSES = 2  # a two-view object with this many unexplained misses is dropped


def _inside(points: np.ndarray, centers: np.ndarray, shapes: np.ndarray) -> np.ndarray:
    """``(x - c)^T M^-1 (x - c) <= 1`` for points (..., 2), ellipse centres (..., 2) and shapes ``M`` (..., 2, 2)."""
    d = points - centers
    det = shapes[..., 0, 0] * shapes[..., 1, 1] - shapes[..., 0, 1] * shapes[..., 1, 0]
    q = (shapes[..., 1, 1] * d[..., 0] ** 2 - 2.0 * shapes[..., 0, 1] * d[..., 0] * d[..., 1]
         + shapes[..., 0, 0] * d[..., 1] ** 2)
    return q <= det


def unexplained_misses(ellipsoid: Ellipsoid, cameras: CameraStack, sizes: np.ndarray,
                       ellipses: Sequence[np.ndarray], seen_views: set[int] | Sequence[int],
                       near_depths: Sequence[np.ndarray] | None = None) -> np.ndarray:
    """Indices of the views (of ``cameras``) that are unexplained misses of ``ellipsoid``.

    ``cameras``: every view's camera (V of them); ``sizes`` (V, 2): each image's ``(width, height)``,
    pixels; ``ellipses``: each view's detections ``(n_v, 5)`` ``(cx, cy, a, b, theta)``, pixels, radians;
    ``seen_views``: the views whose detections make the object (never counted). A view counts when the
    ellipsoid projects there (the validity rule of :mod:`quadric_slam.projection`), its image centre is
    inside the image (``0 <= x <= width - 1``, the same for ``y``) and no detection covers it (the module
    docstring).

    ``near_depths`` (per view, ``(n_v,)``: the camera depth in metres of the near side of the object each
    detection was assigned to, its centre depth less its largest radius; NaN for detections of no object)
    applies the depth rule: a detection whose object's near side lies beyond
    this ellipsoid's far side (centre depth plus largest radius) does not cover it. Without them every
    covering detection counts (``CameraStack.of`` builds ``cameras``).
    """
    image = project_dual_quadrics(cameras.P, ellipsoid.dual_quadric())
    ctr, shape = image.center, image.shape
    sizes = np.asarray(sizes, float)
    candidate = (image.valid & (ctr[:, 0] >= 0) & (ctr[:, 1] >= 0)
                 & (ctr[:, 0] <= sizes[:, 0] - 1) & (ctr[:, 1] <= sizes[:, 1] - 1))
    candidate[list(seen_views)] = False
    far_side = None if near_depths is None else cameras.depths(ellipsoid.center) + float(np.max(ellipsoid.radii))
    misses = []
    for v in np.flatnonzero(candidate):
        e = np.asarray(ellipses[v], float).reshape(-1, 5)
        if len(e):
            covered = _inside(ctr[v], e[:, :2], ellipse_shape_matrix(e)) | _inside(e[:, :2], ctr[v], shape[v])
            if far_side is not None:
                covered &= ~(np.asarray(near_depths[v], float) > far_side[v])  # NaN (no object) still covers
            if covered.any():
                continue
        misses.append(int(v))
    return np.asarray(misses, np.int64)
