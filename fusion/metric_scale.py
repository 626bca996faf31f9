"""Metric scale for scale-free poses (COLMAP and other structure from motion).

Structure from motion recovers the scene up to one unknown scale ``s``: the
cameras' centres and every fruit's centre and radii are ``s`` times the
metric ones, the rotations and the images are unchanged. Because projection is
invariant to scaling the whole scene, the fusion can run in model units and
scaling the camera centres by ``s`` gives the metric answer exactly (the same
detections, association and refinement, every length times ``s``).

Two ways to know ``s``:

* ``--known-distance A B D``: the camera centres of views ``A`` and ``B`` are
  ``D`` metres apart (a tape measure, a robot's odometry);
* ``--fruit-diameter D``: the median fruit is ``D`` metres across (a size
  prior: positions become metric, but the sizes then only say which fruit is
  bigger than which).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from quadric_slam.camera import Camera
from quadric_slam.errors import InputError


def scale_cameras(cameras: Mapping[str, Camera], s: float) -> dict[str, Camera]:
    """The cameras of the scene scaled by ``s`` about the world origin (centres times ``s``)."""
    out = {}
    for name, c in cameras.items():
        c2w = c.camera_to_world.copy()
        c2w[:3, 3] *= s
        out[name] = Camera(c.K, c.width, c.height, c2w, c.distortion)
    return out


def known_distance_scale(cameras: Mapping[str, Camera], image_a: str, image_b: str, metres: str | float) -> float:
    """``s`` such that views ``image_a`` and ``image_b`` end ``metres`` apart; InputError (naming
    ``--known-distance``) for an unknown view, a non-positive distance or coincident centres."""
    where = "--known-distance"
    try:
        d = float(metres)
    except ValueError:
        raise InputError(where, None, "METRES", f"expected a distance in metres, got {metres!r}") from None
    if not np.isfinite(d) or d <= 0:
        raise InputError(where, None, "METRES", f"must be a positive distance in metres, got {metres!r}")
    for field, name in (("IMAGE_A", image_a), ("IMAGE_B", image_b)):
        if name not in cameras:
            raise InputError(where, None, field, f"{name!r} is not a view of the poses (views: "
                             + ", ".join(list(cameras)[:5]) + (", ..." if len(cameras) > 5 else "") + ")")
    model = float(np.linalg.norm(cameras[image_a].center - cameras[image_b].center))
    if model <= 1e-12 * max(1.0, max(float(np.linalg.norm(c.center)) for c in cameras.values())):
        raise InputError(where, None, None,
                         f"the camera centres of {image_a!r} and {image_b!r} coincide; pick two views taken apart")
    return d / model


def fruit_diameter_scale(radii: Sequence[np.ndarray], metres: float) -> float | None:
    """``s`` such that the median fruit's mean diameter (``2 mean(radii)``) is ``metres``; None when
    no fruit was localized (the scale cannot be known from the fruit)."""
    if len(radii) == 0:
        return None
    diam = 2.0 * np.mean(np.asarray(radii, float).reshape(-1, 3), axis=1)
    return float(metres) / float(np.median(diam))
