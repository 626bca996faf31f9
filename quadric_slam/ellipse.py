"""Ellipses, conics and dual conics in image coordinates.

Conventions (DESIGN.md): pixels in OpenCV convention (pixel centres at integer
coordinates, ``u`` right, ``v`` down). An ellipse is ``(cx, cy, a, b, theta)``:
centre, semi-major ``a >= b > 0`` in pixels, ``theta`` in ``(-pi/2, pi/2]``
from the +u axis to the major axis, positive toward +v (Eq. 2 of the paper).

Every function is vectorised over leading batch dimensions: an ellipse array
has shape ``(..., 5)``, a conic ``(..., 3, 3)``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import GeometryError

HALF_PI = np.pi / 2


def wrap_angle_half_pi(theta: np.ndarray) -> np.ndarray:
    """Wrap angles (radians) into ``(-pi/2, pi/2]`` (an ellipse's axis is defined modulo pi)."""
    theta = np.asarray(theta, dtype=float)
    wrapped = HALF_PI - np.mod(HALF_PI - theta, np.pi)
    return wrapped


def angle_difference(theta1: np.ndarray, theta2: np.ndarray) -> np.ndarray:
    """Signed difference ``theta1 - theta2`` modulo pi, in ``(-pi/2, pi/2]`` radians."""
    return wrap_angle_half_pi(np.asarray(theta1, float) - np.asarray(theta2, float))


def abs_angle_difference(theta1: np.ndarray, theta2: np.ndarray) -> np.ndarray:
    """Unsigned axis-angle error modulo pi, in ``[0, pi/2]`` radians."""
    return np.abs(angle_difference(theta1, theta2))


def normalize_ellipses(ellipses: np.ndarray) -> np.ndarray:
    """Return ellipses with ``a >= b`` (swapping and rotating by pi/2) and theta wrapped.

    Raises :class:`GeometryError` for non-finite values or a non-positive axis.
    """
    e = np.array(ellipses, dtype=float, copy=True)
    if e.shape[-1] != 5:
        raise ValueError(f"ellipse arrays end in 5 values (cx, cy, a, b, theta), got shape {e.shape}")
    if not np.all(np.isfinite(e)):
        raise GeometryError("ellipse has a non-finite value")
    if np.any(e[..., 2:4] <= 0):
        raise GeometryError("ellipse axes must be positive")
    swap = e[..., 2] < e[..., 3]
    a = np.where(swap, e[..., 3], e[..., 2])
    b = np.where(swap, e[..., 2], e[..., 3])
    e[..., 2], e[..., 3] = a, b
    e[..., 4] = wrap_angle_half_pi(e[..., 4] + np.where(swap, HALF_PI, 0.0))
    return e


def ellipse_shape_matrix(ellipses: np.ndarray) -> np.ndarray:
    """The 2x2 matrix ``M = R diag(a^2, b^2) R^T``: the ellipse is ``(x-c)^T M^-1 (x-c) = 1``."""
    e = np.asarray(ellipses, float)
    c, s = np.cos(e[..., 4]), np.sin(e[..., 4])
    a2, b2 = e[..., 2] ** 2, e[..., 3] ** 2
    m = np.empty(e.shape[:-1] + (2, 2))
    m[..., 0, 0] = a2 * c * c + b2 * s * s
    m[..., 1, 1] = a2 * s * s + b2 * c * c
    m[..., 0, 1] = m[..., 1, 0] = (a2 - b2) * c * s
    return m


def ellipse_to_dual_conic(ellipses: np.ndarray) -> np.ndarray:
    """Dual conic ``C*`` (3x3), normalised so that ``C*[2, 2] = -1``.

    ``C* = H diag(M, -1) H^T`` with ``H = [[I, c], [0, 1]]``; lines ``l`` tangent
    to the ellipse satisfy ``l^T C* l = 0``.
    """
    e = np.asarray(ellipses, float)
    m = ellipse_shape_matrix(e)
    ctr = e[..., :2]
    d = np.empty(e.shape[:-1] + (3, 3))
    d[..., :2, :2] = m - ctr[..., :, None] * ctr[..., None, :]
    d[..., :2, 2] = -ctr
    d[..., 2, :2] = -ctr
    d[..., 2, 2] = -1.0
    return d


def ellipse_to_conic(ellipses: np.ndarray) -> np.ndarray:
    """Point conic ``C`` (3x3) with ``x^T C x = 0`` on the boundary, negative inside.

    Normalised so that ``C = H^-T diag(M^-1, -1) H^-1``: for a pixel ``x = (u, v, 1)``
    the value ``x^T C x = (x-c)^T M^-1 (x-c) - 1``.
    """
    e = np.asarray(ellipses, float)
    m = ellipse_shape_matrix(e)
    a2, b2 = e[..., 2] ** 2, e[..., 3] ** 2
    det = a2 * b2
    minv = np.empty_like(m)
    minv[..., 0, 0] = m[..., 1, 1] / det
    minv[..., 1, 1] = m[..., 0, 0] / det
    minv[..., 0, 1] = minv[..., 1, 0] = -m[..., 0, 1] / det
    ctr = e[..., :2]
    mc = np.einsum("...ij,...j->...i", minv, ctr)
    c = np.empty(e.shape[:-1] + (3, 3))
    c[..., :2, :2] = minv
    c[..., :2, 2] = -mc
    c[..., 2, :2] = -mc
    c[..., 2, 2] = np.einsum("...i,...i->...", ctr, mc) - 1.0
    return c


def ellipse_from_center_and_shape(ctr: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Ellipse parameters from centre (..., 2) and a positive-definite shape matrix M (..., 2, 2): the
    inverse of :func:`ellipse_shape_matrix` (a >= b, theta wrapped to (-pi/2, pi/2])."""
    m00, m11, m01 = m[..., 0, 0], m[..., 1, 1], 0.5 * (m[..., 0, 1] + m[..., 1, 0])
    half_tr = 0.5 * (m00 + m11)
    rad = np.sqrt(0.25 * (m00 - m11) ** 2 + m01**2)
    lam_max, lam_min = half_tr + rad, half_tr - rad
    if np.any(~np.isfinite(lam_min)) or np.any(lam_min <= 0):
        raise GeometryError("conic is not a real ellipse (shape matrix not positive definite)")
    theta = 0.5 * np.arctan2(2 * m01, m00 - m11)
    out = np.empty(ctr.shape[:-1] + (5,))
    out[..., :2] = ctr
    out[..., 2] = np.sqrt(lam_max)
    out[..., 3] = np.sqrt(lam_min)
    out[..., 4] = wrap_angle_half_pi(theta)
    return out


def mean_ellipse_pairs(e1: np.ndarray, e2: np.ndarray) -> np.ndarray:
    """``(N, 5)``: the mean of ellipses ``e1[k]`` and ``e2[k]`` (both ``(N, 5)``, pixels / radians): the mean
    centre and the mean shape matrix ``M = R diag(a^2, b^2) R^T`` (:func:`ellipse_shape_matrix`), so the
    angle is averaged as a doubled angle weighted by elongation and ``a`` / ``b`` never swap."""
    a, b = np.asarray(e1, float).reshape(-1, 5), np.asarray(e2, float).reshape(-1, 5)
    shape = 0.5 * (ellipse_shape_matrix(a) + ellipse_shape_matrix(b))
    return ellipse_from_center_and_shape(0.5 * (a[:, :2] + b[:, :2]), shape)


def dual_conic_to_ellipse(dual_conics: np.ndarray) -> np.ndarray:
    """Read an ellipse back from a dual conic ``C*`` given up to scale (and sign).

    Raises :class:`GeometryError` when ``C*`` is not the dual of a real ellipse.
    """
    d = np.asarray(dual_conics, float)
    d = 0.5 * (d + np.swapaxes(d, -1, -2))
    scale = -d[..., 2, 2]
    if np.any(~np.isfinite(scale)) or np.any(np.abs(scale) < 1e-300):
        raise GeometryError("dual conic is not an ellipse (C*[2,2] = 0: a parabola or the line at infinity)")
    d = d / scale[..., None, None]
    ctr = -d[..., :2, 2]
    m = d[..., :2, :2] + ctr[..., :, None] * ctr[..., None, :]
    return ellipse_from_center_and_shape(ctr, m)


def conic_to_ellipse(conics: np.ndarray) -> np.ndarray:
    """Read an ellipse back from a point conic ``C`` given up to scale (and sign)."""
    c = np.asarray(conics, float)
    c = 0.5 * (c + np.swapaxes(c, -1, -2))
    a = c[..., :2, :2]
    det = a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] ** 2
    if np.any(~np.isfinite(det)) or np.any(det <= 0):
        raise GeometryError("conic is not an ellipse (its quadratic part is not definite)")
    ainv = np.empty_like(a)
    ainv[..., 0, 0] = a[..., 1, 1] / det
    ainv[..., 1, 1] = a[..., 0, 0] / det
    ainv[..., 0, 1] = ainv[..., 1, 0] = -a[..., 0, 1] / det
    ctr = -np.einsum("...ij,...j->...i", ainv, c[..., :2, 2])
    # value of the conic at the centre: k = c^T A c + 2 b^T c + f  (negative inside)
    k = c[..., 2, 2] + np.einsum("...i,...i->...", c[..., :2, 2], ctr)
    # ellipse: (x-c)^T A (x-c) = -k  =>  M = -k A^-1
    m = -k[..., None, None] * ainv
    return ellipse_from_center_and_shape(ctr, m)


def ellipse_bbox(ellipses: np.ndarray) -> np.ndarray:
    """Axis-aligned bounding box ``[x0, y0, x1, y1]`` of the whole ellipse (Eq. 4).

    ``dx = 2 sqrt(a^2 cos^2 + b^2 sin^2)``, ``dy = 2 sqrt(a^2 sin^2 + b^2 cos^2)``.
    """
    e = np.asarray(ellipses, float)
    c, s = np.cos(e[..., 4]), np.sin(e[..., 4])
    a2, b2 = e[..., 2] ** 2, e[..., 3] ** 2
    hx = np.sqrt(a2 * c * c + b2 * s * s)
    hy = np.sqrt(a2 * s * s + b2 * c * c)
    return np.stack([e[..., 0] - hx, e[..., 1] - hy, e[..., 0] + hx, e[..., 1] + hy], axis=-1)


def box_extended_square_side(boxes: np.ndarray) -> np.ndarray:
    """Side ``Q_l = sqrt(w^2 + h^2)`` of the extended square around boxes ``[x0, y0, x1, y1]``."""
    b = np.asarray(boxes, float)
    return np.hypot(b[..., 2] - b[..., 0], b[..., 3] - b[..., 1])


def ellipse_extended_square_side(ellipses: np.ndarray) -> np.ndarray:
    """``E_l = 2 sqrt(a^2 + b^2)``: the diagonal of the ellipse's bounding box, any theta."""
    e = np.asarray(ellipses, float)
    return 2.0 * np.hypot(e[..., 2], e[..., 3])


def ellipse_area(ellipses: np.ndarray) -> np.ndarray:
    """Area ``pi a b`` in square pixels."""
    e = np.asarray(ellipses, float)
    return np.pi * e[..., 2] * e[..., 3]


def sample_ellipse_points(ellipses: np.ndarray, n: int = 64) -> np.ndarray:
    """``n`` boundary points at equal parameter steps, shape ``(..., n, 2)``, counter-clockwise in (u, v)."""
    e = np.asarray(ellipses, float)
    t = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    c, s = np.cos(e[..., 4])[..., None], np.sin(e[..., 4])[..., None]
    x = e[..., 2][..., None] * np.cos(t)
    y = e[..., 3][..., None] * np.sin(t)
    u = e[..., 0][..., None] + c * x - s * y
    v = e[..., 1][..., None] + s * x + c * y
    return np.stack([u, v], axis=-1)


def fit_ellipse_to_points(points: np.ndarray) -> np.ndarray:
    """Least-squares ellipse through >= 5 boundary points ``(..., N, 2)``: algebraic fit, SVD of the design matrix.

    Returns ``(..., 5)``. Used to cross-check projections and renders; exact for points that
    lie on an ellipse. Points are centred and scaled first (Hartley-style) for conditioning.
    Raises ``ValueError`` for fewer than 5 points and :class:`GeometryError` when the best
    conic is not an ellipse.
    """
    p = np.asarray(points, float)
    if p.ndim < 2 or p.shape[-1] != 2 or p.shape[-2] < 5:
        raise ValueError(f"fitting an ellipse needs (..., N >= 5, 2) points, got shape {p.shape}")
    mean = p.mean(axis=-2)
    scale = np.sqrt(((p - mean[..., None, :]) ** 2).sum(axis=-1).mean(axis=-1) / 2)
    scale = np.where(scale > 0, scale, 1.0)
    q = (p - mean[..., None, :]) / scale[..., None, None]
    x, y = q[..., 0], q[..., 1]
    design = np.stack([x * x, x * y, y * y, x, y, np.ones_like(x)], axis=-1)
    if design.shape[-2] < 6:  # the null vector of a 5 x 6 system needs a square V: pad with a zero row
        design = np.concatenate([design, np.zeros(design.shape[:-2] + (6 - design.shape[-2], 6))], axis=-2)
    _, _, vt = np.linalg.svd(design, full_matrices=False)
    a, b, c, d, e, f = np.moveaxis(vt[..., -1, :], -1, 0)
    conic_n = np.stack([
        np.stack([a, b / 2, d / 2], -1), np.stack([b / 2, c, e / 2], -1), np.stack([d / 2, e / 2, f], -1)
    ], -2)
    t = np.zeros(p.shape[:-2] + (3, 3))
    t[..., 0, 0] = t[..., 1, 1] = 1 / scale
    t[..., :2, 2] = -mean / scale[..., None]
    t[..., 2, 2] = 1.0
    return conic_to_ellipse(np.swapaxes(t, -1, -2) @ conic_n @ t)


@dataclass(frozen=True)
class Ellipse:
    """One ellipse ``(cx, cy, a, b, theta)`` in pixels and radians, normalised on construction."""

    cx: float
    cy: float
    a: float
    b: float
    theta: float

    def __post_init__(self) -> None:
        n = normalize_ellipses(np.array([self.cx, self.cy, self.a, self.b, self.theta], float))
        for name, value in zip(("cx", "cy", "a", "b", "theta"), n):
            object.__setattr__(self, name, float(value))

    @classmethod
    def from_array(cls, values) -> "Ellipse":
        v = np.asarray(values, float).reshape(5)
        return cls(*v)

    def to_array(self) -> np.ndarray:
        return np.array([self.cx, self.cy, self.a, self.b, self.theta])

    @classmethod
    def from_conic(cls, conic: np.ndarray) -> "Ellipse":
        return cls.from_array(conic_to_ellipse(conic))

    @classmethod
    def from_dual_conic(cls, dual_conic: np.ndarray) -> "Ellipse":
        return cls.from_array(dual_conic_to_ellipse(dual_conic))

    def conic(self) -> np.ndarray:
        return ellipse_to_conic(self.to_array())

    def dual_conic(self) -> np.ndarray:
        return ellipse_to_dual_conic(self.to_array())

    def bbox(self) -> np.ndarray:
        return ellipse_bbox(self.to_array())

    def extended_square_side(self) -> float:
        return float(ellipse_extended_square_side(self.to_array()))

    def area(self) -> float:
        return float(ellipse_area(self.to_array()))

    def boundary_points(self, n: int = 64) -> np.ndarray:
        return sample_ellipse_points(self.to_array(), n)
