"""The 3D error measures of the paper's Table 3D (DESIGN.md, "Errors in 3D").

* position: distance between centres (metres);
* size: mean over the three axes of ``|r_est - r_gt| / r_gt`` (a fraction),
  axes paired by sorting the radii;
* rotation (radians): axes paired by sorted radii. Three distinct radii (every
  gap over ``DISTINCT_GAP``): the geodesic angle between the rotations,
  minimised over the four proper axis sign flips. A spheroid (two radii within
  the gap): the angle between the distinct axes, modulo sign. A sphere: ``None``
  (rotation undefined; leave it out of means and count it).
"""
from __future__ import annotations

import numpy as np

from .ellipsoid import Ellipsoid

DISTINCT_GAP = 0.05
_PROPER_FLIPS = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float)


def _relative_gap(r1: float, r2: float) -> float:
    return abs(r1 - r2) / max(r1, r2)


def _sorted_axes(e: Ellipsoid) -> tuple[np.ndarray, np.ndarray]:
    order = np.argsort(e.radii)[::-1]
    rot = e.rotation[:, order]
    if np.linalg.det(rot) < 0:
        rot = rot.copy()
        rot[:, 2] = -rot[:, 2]
    return e.radii[order], rot


def position_error(est: Ellipsoid, gt: Ellipsoid) -> float:
    """Distance between centres, metres."""
    return float(np.linalg.norm(est.center - gt.center))


def size_error(est: Ellipsoid, gt: Ellipsoid) -> float:
    """Mean relative radius error over the three axes (paired by sorted radii), a fraction."""
    r_est = np.sort(est.radii)[::-1]
    r_gt = np.sort(gt.radii)[::-1]
    return float(np.mean(np.abs(r_est - r_gt) / r_gt))


def shape_kind(radii: np.ndarray, gap: float = DISTINCT_GAP) -> str:
    """``"triaxial"``, ``"spheroid"`` or ``"sphere"`` by the relative gaps of the sorted radii."""
    r = np.sort(np.asarray(radii, float))[::-1]
    g01, g12, g02 = _relative_gap(r[0], r[1]), _relative_gap(r[1], r[2]), _relative_gap(r[0], r[2])
    if g02 <= gap:
        return "sphere"
    if g01 <= gap or g12 <= gap:
        return "spheroid"
    return "triaxial"


def rotation_error(est: Ellipsoid, gt: Ellipsoid, gap: float = DISTINCT_GAP) -> float | None:
    """Rotation error in radians with the symmetry rules above; ``None`` for a sphere."""
    r_gt, rot_gt = _sorted_axes(gt)
    _, rot_est = _sorted_axes(est)
    kind = shape_kind(r_gt, gap)
    if kind == "sphere":
        return None
    if kind == "spheroid":
        g01, g12 = _relative_gap(r_gt[0], r_gt[1]), _relative_gap(r_gt[1], r_gt[2])
        axis = 2 if g01 <= g12 else 0  # the axis that differs from the other two
        a, b = rot_gt[:, axis], rot_est[:, axis]
        # atan2(|a x b|, |a . b|): the angle modulo sign, accurate also near 0 (arccos is not)
        return float(np.arctan2(np.linalg.norm(np.cross(a, b)), abs(float(a @ b))))
    # triaxial: geodesic distance min over R_est diag(flip); the best flip has the largest trace
    rel = rot_gt.T @ rot_est  # (3, 3)
    traces = (np.diagonal(rel)[None, :] * _PROPER_FLIPS).sum(axis=1)
    best = rel * _PROPER_FLIPS[int(np.argmax(traces))][None, :]
    # angle = atan2(sin, cos) with sin from the skew part, cos from the trace (accurate at 0 and pi)
    skew = np.array([best[2, 1] - best[1, 2], best[0, 2] - best[2, 0], best[1, 0] - best[0, 1]])
    return float(np.arctan2(0.5 * np.linalg.norm(skew), 0.5 * (np.trace(best) - 1.0)))


def ellipsoid_errors(est: Ellipsoid, gt: Ellipsoid) -> dict:
    """All three errors: ``position_m``, ``size_frac``, ``rotation_rad`` (None for spheres), ``shape_kind``."""
    return {
        "position_m": position_error(est, gt),
        "size_frac": size_error(est, gt),
        "rotation_rad": rotation_error(est, gt),
        "shape_kind": shape_kind(gt.radii),
    }
