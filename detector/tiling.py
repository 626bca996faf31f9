"""Tiles with overlap over a large image, and the merge of their detections into one per object.

A native-scale model (``ModelConfig.image_size == 0``) runs on the image at its working scale; an
image larger than ``tile_size`` on either side is cut into overlapping tiles so memory stays
bounded (one batch of tiles at a time). Tiles start every ``tile_size - overlap`` px and the last
tile of a row or column is flush with the image edge.

Merging (:func:`merge_detections`): an object cut by a tile's *inner* edge (one that is not the
image border) is seen whole by the neighbouring tile whenever it is smaller than the overlap, so
a detection whose visible box touches an inner edge ("cut") yields to an uncut detection of the
same object: a cut detection whose visible box lies mostly inside an uncut detection's ellipse
box is dropped, then one NMS over the ellipses' bounding boxes ranks uncut detections above cut
ones. A cut detection with no uncut rival (an object larger than the overlap) is kept.
"""
from __future__ import annotations

import numpy as np
import torch
from torchvision.ops import nms

from quadric_slam.ellipse import ellipse_bbox

#: px: a visible box this close to an inner tile edge counts as cut by it
EDGE_MARGIN = 1.5
#: IoU of the ellipses' bounding boxes above which two detections are the same object
MERGE_IOU = 0.5
#: a cut detection whose visible box lies this much (area fraction) inside an uncut one is dropped
CUT_INSIDE = 0.5


def tile_origins(length: int, tile: int, overlap: int) -> list[int]:
    """Start offsets of tiles of ``tile`` px along an axis of ``length`` px (one tile if it fits)."""
    if length <= tile:
        return [0]
    step = max(1, tile - overlap)
    starts = list(range(0, length - tile, step))
    starts.append(length - tile)
    return sorted(set(starts))


def tile_grid(width: int, height: int, tile: int, overlap: int) -> list[tuple[int, int, int, int]]:
    """Tiles ``(x0, y0, x1, y1)`` (pixel index ranges, ``x1`` exclusive) covering the image."""
    xs, ys = tile_origins(width, tile, overlap), tile_origins(height, tile, overlap)
    return [(x, y, min(width, x + tile), min(height, y + tile)) for y in ys for x in xs]


def cut_by_inner_edge(boxes: np.ndarray, tile: tuple[int, int, int, int], width: int, height: int,
                      margin: float = EDGE_MARGIN) -> np.ndarray:
    """(N,) bool: the visible box (image pixels, pixel-edge extent) touches an inner edge of ``tile``."""
    b = np.asarray(boxes, float).reshape(-1, 4)
    x0, y0, x1, y1 = tile
    # a tile of pixel indices x0..x1-1 spans [x0 - 0.5, x1 - 0.5]; an edge on the image border is not inner
    cut = np.zeros(len(b), bool)
    if x0 > 0:
        cut |= b[:, 0] <= x0 - 0.5 + margin
    if y0 > 0:
        cut |= b[:, 1] <= y0 - 0.5 + margin
    if x1 < width:
        cut |= b[:, 2] >= x1 - 0.5 - margin
    if y1 < height:
        cut |= b[:, 3] >= y1 - 0.5 - margin
    return cut


def _intersection_over_first(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a), len(b)): area of ``a_i`` inside ``b_j`` over the area of ``a_i`` (boxes xyxy)."""
    lo = np.maximum(a[:, None, :2], b[None, :, :2])
    hi = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(hi - lo, 0, None), axis=2)
    area = np.prod(np.clip(a[:, 2:] - a[:, :2], 1e-9, None), axis=1)
    return inter / area[:, None]


def merge_detections(per_tile: list[dict], cut: list[np.ndarray], iou: float = MERGE_IOU) -> dict:
    """One detection per object from the tiles' detections (already in image pixels).

    ``per_tile``: dicts with ``ellipses`` (N, 5), ``scores`` (N,), ``visible_boxes`` (N, 4) and
    ``sigmas`` (N, 5) or None, and from a refined model ``head_ellipses`` (N, 5), the ellipse head's
    own, which then decide what is one object (the refiner moves ellipses; it does not merge or split
    objects: :mod:`detector.ellipse_refinement`); ``cut``: per tile the (N,) flags of
    :func:`cut_by_inner_edge`. Returns the same keys, highest score first.
    """
    widths = {"ellipses": 5, "scores": 1, "visible_boxes": 4}
    if per_tile and all("head_ellipses" in d for d in per_tile):
        widths["head_ellipses"] = 5
    cat = {k: np.concatenate([np.zeros((0, n))] + [np.asarray(d[k], float).reshape(-1, n) for d in per_tile])
           for k, n in widths.items()}
    cat["scores"] = cat["scores"].reshape(-1)
    has_sigma = bool(per_tile) and all(d.get("sigmas") is not None for d in per_tile)
    sigmas = np.concatenate([np.asarray(d["sigmas"], float).reshape(-1, 5) for d in per_tile]) if has_sigma else None
    flags = np.concatenate([np.zeros(0, bool)] + [np.asarray(c, bool).reshape(-1) for c in cut])
    if len(cat["scores"]) == 0:
        return {**cat, "sigmas": sigmas}
    boxes = ellipse_bbox(cat.get("head_ellipses", cat["ellipses"]))
    alive = np.ones(len(flags), bool)
    if flags.any() and (~flags).any():
        # a cut piece whose visible part lies mostly inside an uncut detection's ellipse box is that object
        alive[flags] = _intersection_over_first(cat["visible_boxes"][flags], boxes[~flags]).max(axis=1) < CUT_INSIDE
    idx = np.nonzero(alive)[0]
    rank = cat["scores"][idx] + np.where(flags[idx], 0.0, 2.0)  # uncut first, by score within each group
    keep = idx[nms(torch.as_tensor(boxes[idx]), torch.as_tensor(rank), iou).numpy()]
    keep = keep[np.argsort(-cat["scores"][keep], kind="stable")]
    out = {k: v[keep] for k, v in cat.items()}
    out["sigmas"] = None if sigmas is None else sigmas[keep]
    return out
