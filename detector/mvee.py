"""Minimum-volume enclosing ellipse (MVEE) of 2D points and of binary masks.

Khachiyan's algorithm as given by Moshtagh (2005), "Minimum volume enclosing
ellipsoids", with d = 2. For points ``p_i`` (i = 1..N) lifted to
``q_i = (p_i, 1)``, the algorithm iterates on weights ``u`` (a point of the
simplex):

    X(u)  = sum_i u_i q_i q_i^T                      (3 x 3)
    M_i   = q_i^T X(u)^-1 q_i                         (all points at once)
    j     = argmax_i M_i
    step  = (M_j - d - 1) / ((d + 1) (M_j - 1))
    u    <- (1 - step) u + step e_j

Moshtagh stops when ``||u_new - u|| < tol``; we use Todd & Yildirim's (2007)
optimality test instead (``max_i M_i <= (1 + tol)(d + 1)``), which bounds the
area's excess, and add their *away steps* (moving weight off the innermost
supporting point when that gains more): the same fixed point, reached in tens
to a few thousand iterations instead of ~1/tol. The ellipse is then

    c = P u,     A = (1/d) (P diag(u) P^T - c c^T)^-1,    (x - c)^T A (x - c) <= 1.

At a finite tolerance the ellipse may leave the extreme points a hair outside;
we scale ``A`` by ``1 / max_i (p_i - c)^T A (p_i - c)`` at the end, so the
returned ellipse always encloses every input point.

The per-point quantities ``M_i`` are one matrix product per iteration; the
iteration also runs over a batch of point sets at once (``khachiyan_mvee``).
The convex hull is taken first (the MVEE of a set is the MVEE of its hull's
vertices), which keeps N small for masks.

Output ellipses follow DESIGN.md: ``(cx, cy, a, b, theta)`` in pixels,
``a >= b > 0``, ``theta`` in ``(-pi/2, pi/2]`` from +u toward +v.

Degenerate inputs (fewer than 3 points, or all points on a line, relative to
the set's extent) have no enclosing ellipse of positive area:
:func:`minimum_volume_enclosing_ellipse` raises :class:`GeometryError` for them.
:func:`mask_to_ellipse` never meets that case for a non-empty mask (a mask whose
pixel centres are collinear is enclosed by its pixel squares instead); an empty
mask raises GeometryError.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy.spatial import ConvexHull

from quadric_slam.ellipse import normalize_ellipses
from quadric_slam.errors import GeometryError

DEFAULT_TOLERANCE = 1e-4
DEFAULT_MAX_ITERATIONS = 10_000
# relative size of the second singular value below which a point set counts as collinear
COLLINEAR_RELATIVE_TOLERANCE = 1e-9
# half the side of a pixel: a mask pixel at integer centre (u, v) covers [u-0.5, u+0.5] x [v-0.5, v+0.5]
HALF_PIXEL = 0.5


def khachiyan_mvee(
    points: np.ndarray,
    tol: float = DEFAULT_TOLERANCE,
    max_iterations: int = DEFAULT_MAX_ITERATIONS,
    away_steps: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Khachiyan's iteration on a batch of 2D point sets of equal size.

    ``points``: ``(B, N, 2)`` (or ``(N, 2)``), each set spanning the plane (not
    collinear; pad a smaller set by repeating one of its points, which changes
    nothing). Returns ``(centres (B, 2), A (B, 2, 2))``: the ellipse
    ``(x - c)^T A (x - c) <= 1`` encloses every point of its set.

    ``tol``: a set stops once ``max_i M_i <= (1 + tol)(d + 1)`` (every point
    inside the ellipse enlarged by ``sqrt(1 + tol)``); its area is then within a
    factor ``(1 + tol)^((d + 1) / 2)`` of the minimum. ``away_steps``: Todd & Yildirim's
    away steps (without them: Moshtagh's plain Khachiyan iteration).
    """
    p = np.asarray(points, dtype=float)
    single = p.ndim == 2
    if single:
        p = p[None]
    if p.ndim != 3 or p.shape[-1] != 2 or p.shape[1] < 3:
        raise ValueError(f"points must have shape (B, N >= 3, 2) or (N >= 3, 2), got {np.shape(points)}")
    if not tol > 0:
        raise ValueError(f"tol must be positive, got {tol}")
    n_sets, n, d = p.shape[0], p.shape[1], 2
    # centre and scale each set for conditioning (the MVEE is affine-equivariant)
    origin = p.mean(axis=1, keepdims=True)
    scale = np.abs(p - origin).max(axis=(1, 2), keepdims=True)
    scale = np.where(scale > 0, scale, 1.0)
    pn = (p - origin) / scale
    q_all = np.concatenate([pn, np.ones((n_sets, n, 1))], axis=2)  # lifted points q_i = (p_i, 1), (B, N, 3)
    u_all = np.full((n_sets, n), 1.0 / n)
    active = np.arange(n_sets)  # sets still iterating
    for _ in range(max_iterations):
        if active.size == 0:
            break
        q, u = q_all[active], u_all[active]
        rows = np.arange(active.size)
        x = np.matmul(np.swapaxes(q * u[:, :, None], 1, 2), q)  # X(u) = Q diag(u) Q^T, (b, 3, 3)
        m = (np.matmul(q, np.linalg.inv(x)) * q).sum(axis=2)  # M_i = q_i^T X^-1 q_i, all points at once
        j = np.argmax(m, axis=1)  # Khachiyan's (toward) step: the point farthest out
        m_j = m[rows, j]
        # optimality: all points within the (1 + tol)-scaled ellipse bounds the area's excess
        # by (1 + tol)^((d + 1) / 2) (Khachiyan; Todd & Yildirim 2007)
        done = m_j <= (1.0 + tol) * (d + 1.0)
        if away_steps:
            k = np.argmin(np.where(u > 0, m, np.inf), axis=1)  # away step: the innermost supporting point
            m_k = m[rows, k]
            use_away = (d + 1.0 - m_k) > (m_j - d - 1.0)
            j = np.where(use_away, k, j)
            m_j = np.where(use_away, m_k, m_j)
        step = (m_j - d - 1.0) / ((d + 1.0) * (m_j - 1.0))
        # an away step (step < 0) may at most remove the point's whole weight
        u_j = u[rows, j]
        step = np.maximum(step, -u_j / np.maximum(1.0 - u_j, 1e-300))
        step = np.where(done, 0.0, step)
        u = (1.0 - step)[:, None] * u
        u[rows, j] += step
        u_all[active] = np.maximum(u, 0.0)
        active = active[~done]
    u = u_all
    center_n = np.einsum("bn,bni->bi", u, pn)  # c = P u
    cov = np.einsum("bn,bni,bnj->bij", u, pn, pn) - center_n[:, :, None] * center_n[:, None, :]
    a_n = np.linalg.inv(cov) / d  # A = (1/d) (P diag(u) P^T - c c^T)^-1
    # make the ellipse enclose every point exactly (the iteration stops a hair short of that)
    diff = pn - center_n[:, None, :]
    reach = np.einsum("bni,bij,bnj->bn", diff, a_n, diff).max(axis=1)
    a_n = a_n / np.maximum(reach, 1.0)[:, None, None]
    centers = center_n * scale[:, 0] + origin[:, 0]
    a_mat = a_n / scale**2
    if single:
        return centers[0], a_mat[0]
    return centers, a_mat


def ellipse_from_center_and_matrix(centers: np.ndarray, a_mat: np.ndarray) -> np.ndarray:
    """``(cx, cy, a, b, theta)`` of ``(x - c)^T A (x - c) = 1``: axes ``1/sqrt(eig(A))``.

    Vectorised over leading dimensions; the result is normalised (DESIGN.md).
    """
    c = np.asarray(centers, float)
    a_mat = np.asarray(a_mat, float)
    eigval, eigvec = np.linalg.eigh(a_mat)  # ascending: eigval[..., 0] belongs to the major axis
    if np.any(eigval <= 0) or not np.all(np.isfinite(eigval)):
        raise GeometryError("enclosing ellipse is degenerate (matrix not positive definite)")
    major_dir = eigvec[..., :, 0]
    out = np.empty(c.shape[:-1] + (5,))
    out[..., :2] = c
    out[..., 2] = 1.0 / np.sqrt(eigval[..., 0])
    out[..., 3] = 1.0 / np.sqrt(eigval[..., 1])
    out[..., 4] = np.arctan2(major_dir[..., 1], major_dir[..., 0])
    return normalize_ellipses(out)


def _hull_vertices(points: np.ndarray) -> np.ndarray:
    """Vertices of the convex hull of ``points`` (N, 2); raises GeometryError for degenerate sets."""
    if points.ndim != 2 or points.shape[1] != 2:
        raise ValueError(f"points must have shape (N, 2), got {points.shape}")
    if not np.all(np.isfinite(points)):
        raise GeometryError("points contain a non-finite value")
    if len(points) < 3:
        raise GeometryError(f"an enclosing ellipse of positive area needs at least 3 points, got {len(points)}")
    if _is_collinear(points):
        raise GeometryError("points are collinear (or coincident): their enclosing ellipse has zero area")
    return points[ConvexHull(points).vertices]


def minimum_volume_enclosing_ellipse(
    points: np.ndarray,
    tol: float = DEFAULT_TOLERANCE,
    max_iterations: int = DEFAULT_MAX_ITERATIONS,
) -> np.ndarray:
    """MVEE of 2D points ``(N, 2)`` (pixels) as ``(cx, cy, a, b, theta)``.

    The convex hull is taken first. Raises :class:`GeometryError` for fewer
    than 3 points or collinear points (no ellipse of positive area).
    """
    p = np.asarray(points, dtype=float)
    hull = _hull_vertices(p)
    center, a_mat = khachiyan_mvee(hull, tol=tol, max_iterations=max_iterations)
    return ellipse_from_center_and_matrix(center, a_mat)


def minimum_volume_enclosing_ellipses(
    point_sets: Sequence[np.ndarray],
    tol: float = DEFAULT_TOLERANCE,
    max_iterations: int = DEFAULT_MAX_ITERATIONS,
) -> np.ndarray:
    """MVEE of each of several 2D point sets, iterated together; ``(B, 5)``.

    Each set's hull is padded to the largest hull by repeating its first vertex
    (a repeated point does not change the MVEE). Degenerate sets raise GeometryError.
    """
    hulls = [_hull_vertices(np.asarray(s, dtype=float)) for s in point_sets]
    if not hulls:
        return np.zeros((0, 5))
    n = max(len(h) for h in hulls)
    padded = np.stack([np.concatenate([h, np.repeat(h[:1], n - len(h), axis=0)]) for h in hulls])
    centers, a_mat = khachiyan_mvee(padded, tol=tol, max_iterations=max_iterations)
    return ellipse_from_center_and_matrix(centers, a_mat)


def mask_boundary_centers(mask: np.ndarray) -> np.ndarray:
    """Pixel centres ``(K, 2)`` in (u, v) of the mask's boundary pixels.

    A boundary pixel is a mask pixel with a 4-neighbour outside the mask (or
    outside the image); the convex hull of these centres is the hull of all the
    mask's pixel centres.
    """
    m = np.asarray(mask, dtype=bool)
    if m.ndim != 2:
        raise ValueError(f"mask must be 2D (H, W), got shape {m.shape}")
    padded = np.pad(m, 1, constant_values=False)
    interior = (
        padded[1:-1, 1:-1] & padded[:-2, 1:-1] & padded[2:, 1:-1] & padded[1:-1, :-2] & padded[1:-1, 2:]
    )
    v, u = np.nonzero(m & ~interior)
    return np.stack([u, v], axis=1).astype(float)


def _pixel_corners(centers: np.ndarray) -> np.ndarray:
    """The four corners of each pixel square ``[u +- 0.5] x [v +- 0.5]``, ``(4K, 2)``."""
    offsets = HALF_PIXEL * np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    return (centers[:, None, :] + offsets[None]).reshape(-1, 2)


def _is_collinear(points: np.ndarray) -> bool:
    if len(points) < 3:
        return True
    sv = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
    return bool(sv[0] == 0 or sv[1] <= COLLINEAR_RELATIVE_TOLERANCE * sv[0])


def mask_fit_points(mask: np.ndarray) -> np.ndarray:
    """The points whose MVEE is the mask's ellipse (see :func:`mask_to_ellipse`)."""
    centers = mask_boundary_centers(mask)
    if len(centers) == 0:
        raise GeometryError("mask is empty: no ellipse to fit")
    return _pixel_corners(centers) if _is_collinear(centers) else centers


def mask_to_ellipse(mask: np.ndarray, tol: float = DEFAULT_TOLERANCE) -> np.ndarray:
    """Ellipse ``(cx, cy, a, b, theta)`` fitted to a boolean mask ``(H, W)`` by the MVEE.

    Which points: the pixel centres of the mask (through the hull of its
    boundary pixels' centres), with no expansion. A raster of an ellipse
    (``rasterize_ellipse``: the pixels whose centre lies inside) has its extreme
    pixel centres within a small fraction of a pixel of the true boundary, so
    the MVEE of the centres recovers the ellipse closely: over 300 random
    ellipses with axes of 2.5 to 40 px, the semi-axes come out 0.07 px small on
    average (worst 0.5 px), the centre within 0.25 px (tests/detector/test_mvee.py).
    Enclosing the pixel squares instead overshoots by 0.6 px on average.

    A mask whose pixel centres are collinear (a single row, column or pixel)
    falls back to enclosing its pixel squares (corners), which always span the
    plane. Raises GeometryError for an empty mask.
    """
    return masks_to_ellipses(np.asarray(mask, bool)[None], tol=tol)[0]


def masks_to_ellipses(masks: np.ndarray, tol: float = DEFAULT_TOLERANCE) -> np.ndarray:
    """Ellipses ``(B, 5)`` fitted to boolean masks ``(B, H, W)``, one Khachiyan run over the batch.

    See :func:`mask_to_ellipse`. Raises GeometryError when a mask is empty
    (callers that may meet empty masks filter them out first).
    """
    m = np.asarray(masks, dtype=bool)
    if m.ndim != 3:
        raise ValueError(f"masks must have shape (B, H, W), got {m.shape}")
    empty = ~m.any(axis=(1, 2))
    if empty.any():
        raise GeometryError(f"mask {int(np.argmax(empty))} is empty: no ellipse to fit")
    return minimum_volume_enclosing_ellipses([mask_fit_points(mi) for mi in m], tol=tol)
