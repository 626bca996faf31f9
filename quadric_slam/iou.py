"""Ellipse intersection-over-union, two ways.

* :func:`ellipse_iou` is geometric and works for ellipses anywhere (inside or
  outside the image): each ellipse becomes an inscribed polygon of
  ``POLYGON_VERTICES`` vertices and the polygons are clipped with shapely
  (GEOS). An inscribed regular n-gon loses a relative area of
  ``1 - sin(2 pi/n) n / (2 pi) ~ (2 pi/n)^2 / 6`` (6.3e-6 at n = 1024, also for
  the affinely stretched polygon of an ellipse), so the IoU error is bounded
  by about 1.3e-5, well under 1e-4.
* :func:`mask_iou` / :func:`ellipse_mask_iou` compare rasterised masks. A pixel
  belongs to an ellipse when its *centre* (integer ``(u, v)``, OpenCV
  convention) satisfies ``x^T C x <= 0``.
"""
from __future__ import annotations

import numpy as np
import shapely

from .ellipse import ellipse_bbox, ellipse_to_conic, sample_ellipse_points

POLYGON_VERTICES = 1024


def ellipse_polygons(ellipses: np.ndarray, n: int = POLYGON_VERTICES) -> np.ndarray:
    """Shapely polygons (an object array, shape ``(N,)``) inscribed in ``(N, 5)`` ellipses."""
    e = np.asarray(ellipses, float).reshape(-1, 5)
    return shapely.polygons(sample_ellipse_points(e, n))


def _iou_of_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of paired ``(K, 5)`` ellipses by polygon clipping, clipped to [0, 1].

    Each pair is moved so that the first ellipse's centre is the origin before
    clipping: GEOS then works on small coordinates, so far-away ellipses (an image
    origin thousands of pixels away) keep full precision.
    """
    shift = np.zeros_like(a)
    shift[:, :2] = a[:, :2]
    pa, pb = ellipse_polygons(a - shift), ellipse_polygons(b - shift)
    inter = shapely.area(shapely.intersection(pa, pb))
    union = shapely.area(pa) + shapely.area(pb) - inter
    return np.clip(np.where(union > 0, inter / np.maximum(union, 1e-300), 0.0), 0.0, 1.0)


def ellipse_iou(e1: np.ndarray, e2: np.ndarray) -> np.ndarray:
    """IoU of paired ellipses ``(..., 5)`` and ``(..., 5)`` (broadcast), in [0, 1]."""
    a, b = np.broadcast_arrays(np.asarray(e1, float), np.asarray(e2, float))
    shape = a.shape[:-1]
    a, b = a.reshape(-1, 5), b.reshape(-1, 5)
    out = np.zeros(len(a))
    ba, bb = ellipse_bbox(a), ellipse_bbox(b)
    overlap = (
        (np.minimum(ba[:, 2], bb[:, 2]) > np.maximum(ba[:, 0], bb[:, 0]))
        & (np.minimum(ba[:, 3], bb[:, 3]) > np.maximum(ba[:, 1], bb[:, 1]))
    )
    if overlap.any():
        out[overlap] = _iou_of_pairs(a[overlap], b[overlap])
    return out.reshape(shape)


def ellipse_iou_matrix(e1: np.ndarray, e2: np.ndarray) -> np.ndarray:
    """IoU of every ellipse in ``(N, 5)`` against every ellipse in ``(M, 5)``: shape ``(N, M)``.

    Pairs whose bounding boxes do not overlap are 0 without clipping.
    """
    a = np.asarray(e1, float).reshape(-1, 5)
    b = np.asarray(e2, float).reshape(-1, 5)
    out = np.zeros((len(a), len(b)))
    if len(a) == 0 or len(b) == 0:
        return out
    ba, bb = ellipse_bbox(a), ellipse_bbox(b)
    overlap = (
        (np.minimum(ba[:, None, 2], bb[None, :, 2]) > np.maximum(ba[:, None, 0], bb[None, :, 0]))
        & (np.minimum(ba[:, None, 3], bb[None, :, 3]) > np.maximum(ba[:, None, 1], bb[None, :, 1]))
    )
    i, j = np.nonzero(overlap)
    if len(i):
        out[i, j] = _iou_of_pairs(a[i], b[j])
    return out


def rasterize_ellipse(ellipse: np.ndarray, width: int, height: int) -> np.ndarray:
    """Boolean mask ``(height, width)``: pixels whose centre lies inside or on the ellipse."""
    conic = ellipse_to_conic(np.asarray(ellipse, float).reshape(5))
    u = np.arange(width, dtype=float)
    v = np.arange(height, dtype=float)[:, None]
    val = conic[0, 0] * u * u + 2 * conic[0, 1] * u * v + conic[1, 1] * v * v
    val = val + 2 * conic[0, 2] * u + 2 * conic[1, 2] * v + conic[2, 2]
    return val <= 0


def mask_iou(m1: np.ndarray, m2: np.ndarray) -> float:
    """IoU of two boolean masks of the same shape (0 when both are empty)."""
    m1, m2 = np.asarray(m1, bool), np.asarray(m2, bool)
    union = np.logical_or(m1, m2).sum()
    return float(np.logical_and(m1, m2).sum() / union) if union else 0.0


def ellipse_mask_iou(e1: np.ndarray, e2: np.ndarray, width: int, height: int) -> float:
    """IoU of two ellipses rasterised on a ``width x height`` image (parts outside are cut off)."""
    return mask_iou(rasterize_ellipse(e1, width, height), rasterize_ellipse(e2, width, height))
