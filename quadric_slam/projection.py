"""The one projection of a dual quadric and the one "does it project" rule (DESIGN.md, Projection).

Every part of the project that images an ellipsoid goes through here: the ellipse factor
(:mod:`quadric_slam.quadric_factor`), :meth:`quadric_slam.ellipsoid.Ellipsoid.project`, the sphere
hypotheses of the association and the track verification (:mod:`fusion`), and the closed-form
initialisation's "in front of every camera" check.

Projection: ``C* = P Q* P^T`` with ``P = K [R | t]`` (3x4, world to pixels) and ``Q*`` the dual
quadric normalised to ``Q*[3,3] = -1`` (:func:`quadric_slam.ellipsoid.dual_quadric_from_parts`).

**Validity rule.** The image of an ellipsoid is an ellipse exactly when the ellipsoid lies wholly in
front of the camera's principal plane (``z = 0`` in camera coordinates); then the camera centre is
outside it too. With ``Q*[3,3] = -1`` and ``K``'s last row ``(0, 0, 1)`` this reads off ``C*``: for the
principal plane ``pi`` (``P``'s last row), ``C*[2,2] = pi^T Q* pi = h^2 - z^2`` where ``z`` is the
centre's depth and ``h`` the ellipsoid's half-extent along the optical axis, so the rule is

    ``z > 0`` and ``C*[2,2] < 0``   (``z = -(P Q*)[2,3]``, metres)

and, as a guard against rounding at the boundary, the shape matrix read back below is positive
definite (implied by the two conditions in exact arithmetic).

Read-back: centre ``ctr = C*[:2,2] / C*[2,2]`` (pixels) and shape ``M = -C*[:2,:2] / C*[2,2] +
ctr ctr^T`` (``M = R diag(a^2, b^2) R^T``, pixels^2). All functions are batched over leading axes.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class ConicImage:
    """The images of dual quadrics in cameras (leading axes ``...`` as broadcast from ``P`` and ``Q*``).

    ``dual_conic`` (..., 3, 3): ``C* = P Q* P^T`` (scale of ``Q*[3,3] = -1``). ``depth`` (...): the centre's
    camera depth, metres. ``valid`` (...): the validity rule of the module docstring. ``center`` (..., 2)
    and ``shape`` (..., 2, 2): the ellipse's centre and ``M`` (pixels); where not ``valid`` they hold
    finite placeholders (centre 0, shape identity) that callers must not use.
    """

    dual_conic: np.ndarray
    depth: np.ndarray
    valid: np.ndarray
    center: np.ndarray
    shape: np.ndarray


def dual_conic(p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``C* = P Q* P^T`` (..., 3, 3) and the centre depth ``z = -(P Q*)[2,3]`` (...) for ``P`` (..., 3, 4),
    ``Q*`` (..., 4, 4).

    One camera and many quadrics (``P`` 3x4, ``Q*`` (H, 4, 4)) take two matrix products over the whole batch.
    """
    p = np.asarray(p, float)
    q = np.asarray(q, float)
    if p.ndim == 2 and q.ndim == 3:
        h = len(q)
        qpt = (q.reshape(4 * h, 4) @ p.T).reshape(h, 4, 3)  # Q* P^T
        c = (p @ qpt.transpose(1, 0, 2).reshape(4, 3 * h)).reshape(3, h, 3).transpose(1, 0, 2)
        return c, -(q[:, :, 3] @ p[2])
    pq = p @ q
    return pq @ np.swapaxes(p, -1, -2), -pq[..., 2, 3]


def dual_conic_of_spheres(p: np.ndarray, centers: np.ndarray, radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`dual_conic` of spheres (centres (H, 3), radii (H,), metres) in one camera ``P`` (3, 4), written out.

    A sphere's ``Q* = T diag(r^2, r^2, r^2, -1) T^T`` (``T = [[I, c], [0, 1]]``,
    :func:`quadric_slam.ellipsoid.dual_quadric_from_parts` with equal radii) gives
    ``C* = (P T) diag(r^2, r^2, r^2, -1) (P T)^T = r^2 P3 P3^T - x x^T`` with ``P3 = P[:, :3]`` and
    ``x = P [c; 1]``, whose last entry is the centre's depth: the same product without forming the 4x4 matrices.
    """
    p = np.asarray(p, float)
    c = np.asarray(centers, float).reshape(-1, 3)
    r = np.asarray(radii, float).reshape(-1)
    x = c @ p[:, :3].T + p[:, 3]
    m0 = p[:, :3] @ p[:, :3].T
    return (r * r)[:, None, None] * m0 - x[:, :, None] * x[:, None, :], x[:, 2]


def _read_back(c00, c01, c02, c11, c12, g, depth):
    """The validity rule and read-back on the six upper entries of ``C*`` (arrays of one shape): ``valid``, the
    centre ``(x0, x1)`` and the shape entries ``(m00, m01, m11)`` (placeholders where not valid)."""
    with np.errstate(invalid="ignore", over="ignore"):
        valid = (depth > 0.0) & (g < 0.0) & np.isfinite(c00 + c01 + c02 + c11 + c12 + g)
        gs = np.where(valid, g, -1.0)
        x0, x1 = np.where(valid, c02 / gs, 0.0), np.where(valid, c12 / gs, 0.0)
        m00, m01, m11 = x0 * x0 - c00 / gs, x0 * x1 - c01 / gs, x1 * x1 - c11 / gs
        valid &= (m00 * m11 - m01 * m01 > 0.0) & (m00 > 0.0)
    return valid, x0, x1, np.where(valid, m00, 1.0), np.where(valid, m01, 0.0), np.where(valid, m11, 1.0)


def image_parts(c: np.ndarray, depth: np.ndarray) -> ConicImage:
    """Apply the validity rule to dual conics ``C*`` (..., 3, 3) with centre depths (...) and read the ellipses back.

    ``C*`` is read as symmetric (its upper triangle). Works on the six entries as whole arrays (no reductions
    over the short matrix axes, which cost more per conic than the arithmetic).
    """
    c = np.asarray(c, float)
    depth = np.asarray(depth, float)
    valid, x0, x1, m00, m01, m11 = _read_back(c[..., 0, 0], c[..., 0, 1], c[..., 0, 2], c[..., 1, 1], c[..., 1, 2],
                                               c[..., 2, 2], depth)
    shape = np.stack([np.stack([m00, m01], axis=-1), np.stack([m01, m11], axis=-1)], axis=-2)
    return ConicImage(c, depth, valid, np.stack([x0, x1], axis=-1), shape)


def sphere_image_entries(p: np.ndarray, centers: np.ndarray, radii: np.ndarray) -> tuple[np.ndarray, ...]:
    """:func:`image_parts` of :func:`dual_conic_of_spheres` without forming the (H, 3, 3) conics: the same
    arithmetic on the six entries only. Returns ``valid`` (H,), the centre ``x0, x1`` (H,) and the shape
    entries ``m00, m01, m11`` (H,) (placeholders where not valid), bit for bit those of the two functions."""
    p = np.asarray(p, float)
    c = np.asarray(centers, float).reshape(-1, 3)
    r = np.asarray(radii, float).reshape(-1)
    x = c @ p[:, :3].T + p[:, 3]
    m0 = p[:, :3] @ p[:, :3].T
    r2 = r * r
    x0, x1, x2 = x[:, 0], x[:, 1], x[:, 2]
    return _read_back(r2 * m0[0, 0] - x0 * x0, r2 * m0[0, 1] - x0 * x1, r2 * m0[0, 2] - x0 * x2,
                      r2 * m0[1, 1] - x1 * x1, r2 * m0[1, 2] - x1 * x2, r2 * m0[2, 2] - x2 * x2, x2)


def project_dual_quadrics(p: np.ndarray, q: np.ndarray) -> ConicImage:
    """The images of dual quadrics ``Q*`` (..., 4, 4; ``Q*[3,3] = -1``) by cameras ``P`` (..., 3, 4), with the
    validity rule."""
    return image_parts(*dual_conic(p, q))


def sqrt_shape(m: np.ndarray) -> np.ndarray:
    """``S = M^(1/2)`` (..., 2, 2) of positive-definite 2x2 matrices:
    ``(M + sqrt(det M) I) / sqrt(tr M + 2 sqrt(det M))``."""
    m = np.asarray(m, float)
    delta = np.sqrt(m[..., 0, 0] * m[..., 1, 1] - m[..., 0, 1] * m[..., 1, 0])
    tau = np.sqrt(m[..., 0, 0] + m[..., 1, 1] + 2.0 * delta)
    return (m + delta[..., None, None] * np.eye(2)) / tau[..., None, None]
