"""Writing the synthetic datasets: COCO+ellipse sets, scene folders, atomic file writes.

Annotation conventions (DESIGN.md, "2D training and test sets"), for every object:

- ``ellipse``: the whole object ``[cx, cy, a, b, theta]`` (pixel-centre convention).
- ``segmentation``: the visible mask as COCO RLE (``pycocotools.mask.encode``,
  ``counts`` decoded to ``str``); ``area``: its pixel count.
- ``bbox``: the visible box ``[x, y, w, h]`` enclosing the visible pixels, with
  pixel ``(u, v)`` covering ``[u - 0.5, u + 0.5] x [v - 0.5, v + 0.5]`` (pixel
  centres at integer coordinates), so ``x = u_min - 0.5``, ``w = u_max - u_min + 1``.
  This is ``pycocotools.mask.toBbox`` of the mask shifted by -0.5 px.
- ``visibility`` r_o = visible pixel count / whole-ellipse pixel count, where the
  whole-ellipse count is the number of pixel centres of the image that lie
  inside or on the whole ellipse (``quadric_slam.iou.rasterize_ellipse``: the
  whole ellipse rasterised and clipped to the image). Parts of an object outside
  the image therefore count as neither visible nor hidden.
- ``category_id`` 1, ``iscrowd`` 0.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable

import cv2
import numpy as np
from pycocotools import mask as mask_utils

from quadric_slam.ellipse import ellipse_to_conic
from quadric_slam.scene_io import atomic_write_bytes, atomic_write_json

CATEGORY = {"id": 1, "name": "object", "supercategory": "object"}


def write_png_atomic(path: str | Path, rgb: np.ndarray, compression: int | None = None) -> None:
    """Write an RGB uint8 image ``(H, W, 3)`` as PNG (cv2, RGB->BGR), atomically; deterministic bytes.

    ``compression``: the PNG zlib level 0-9 (None: OpenCV's default).
    """
    params = [] if compression is None else [cv2.IMWRITE_PNG_COMPRESSION, int(compression)]
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]), params)
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    atomic_write_bytes(Path(path), buf.tobytes())


def to_uint8(img: np.ndarray) -> np.ndarray:
    """Float RGB in [0, 1] to uint8 (rounded, clipped)."""
    return np.clip(np.rint(np.asarray(img) * 255.0), 0, 255).astype(np.uint8)


def rasterized_ellipse_counts(ellipses: np.ndarray, width: int, height: int) -> np.ndarray:
    """Number of pixel centres inside or on each ellipse ``(N, 5)``, within the image: ``(N,)`` ints.

    Equal to ``rasterize_ellipse(e, width, height).sum()`` for each ellipse (same implicit test).
    """
    e = np.asarray(ellipses, float).reshape(-1, 5)
    if len(e) == 0:
        return np.zeros(0, np.int64)
    return rasterized_ellipse_masks(e, width, height).sum(axis=(1, 2))


def rasterized_ellipse_masks(ellipses: np.ndarray, width: int, height: int) -> np.ndarray:
    """Boolean masks ``(N, H, W)``: pixel centres inside or on each ellipse (the implicit conic test)."""
    e = np.asarray(ellipses, float).reshape(-1, 5)
    c = ellipse_to_conic(e)  # (N, 3, 3)
    u = np.arange(width, dtype=float)[None, None, :]
    v = np.arange(height, dtype=float)[None, :, None]
    cc = lambda i, j: c[:, i, j][:, None, None]  # noqa: E731
    val = cc(0, 0) * u * u + 2 * cc(0, 1) * u * v + cc(1, 1) * v * v + 2 * cc(0, 2) * u + 2 * cc(1, 2) * v + cc(2, 2)
    return val <= 0


def visible_box(mask: np.ndarray) -> list[float]:
    """``[x, y, w, h]`` of a non-empty boolean mask in the pixel-centre convention (see module docstring)."""
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    return [float(cols[0]) - 0.5, float(rows[0]) - 0.5, float(cols[-1] - cols[0] + 1), float(rows[-1] - rows[0] + 1)]


def encode_rle(mask: np.ndarray) -> dict:
    """COCO RLE of a boolean mask with ``counts`` as ``str`` (JSON-ready)."""
    rle = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
    return {"size": [int(rle["size"][0]), int(rle["size"][1])], "counts": rle["counts"].decode("ascii")}


def object_annotations(
    ids: np.ndarray,
    ellipses: np.ndarray,
    object_ids: Iterable[int] | None = None,
    min_visibility: float = 0.0,
    max_visibility: float = 1.0,
    min_area: int = 1,
    extra: list[dict] | None = None,
) -> list[dict]:
    """COCO annotations (without ``id``/``image_id``) for the objects of one image.

    ``ids`` is the id buffer ``(H, W)``: the value ``i`` marks pixels where object
    ``i`` (row ``i`` of ``ellipses``) is visible. Objects whose visibility r_o lies
    outside ``[min_visibility, max_visibility]`` or whose visible area is under
    ``min_area`` pixels are left out. ``extra[i]`` adds fields to object ``i``'s entry.
    """
    ellipses = np.asarray(ellipses, float).reshape(-1, 5)
    h, w = ids.shape
    whole = rasterized_ellipse_counts(ellipses, w, h)
    visible = np.bincount(ids[ids >= 0].ravel(), minlength=len(ellipses))[: len(ellipses)]
    object_ids = list(range(len(ellipses))) if object_ids is None else list(object_ids)
    out = []
    for i in range(len(ellipses)):
        if visible[i] < max(1, min_area) or whole[i] == 0:
            continue
        r_o = min(1.0, float(visible[i]) / float(whole[i]))
        if not (min_visibility <= r_o <= max_visibility):
            continue
        mask = ids == i
        ann = {
            "category_id": CATEGORY["id"],
            "iscrowd": 0,
            "bbox": visible_box(mask),
            "area": int(visible[i]),
            "segmentation": encode_rle(mask),
            "ellipse": [float(x) for x in ellipses[i]],
            "visibility": r_o,
            "object_id": int(object_ids[i]),
        }
        if extra is not None:
            ann.update(extra[i])
        out.append(ann)
    return out


class CocoBuilder:
    """Collects images and annotations in order and writes one COCO+ellipse JSON."""

    def __init__(self, description: str) -> None:
        self.info = {"description": description}
        self.images: list[dict] = []
        self.annotations: list[dict] = []

    def add_image(self, file_name: str, width: int, height: int, annotations: list[dict], **fields: Any) -> int:
        image_id = len(self.images) + 1
        self.images.append({"id": image_id, "file_name": file_name, "width": int(width), "height": int(height),
                            **fields})
        for ann in annotations:
            self.annotations.append({"id": len(self.annotations) + 1, "image_id": image_id, **ann})
        return image_id

    def to_dict(self) -> dict:
        return {"info": self.info, "images": self.images, "annotations": self.annotations, "categories": [CATEGORY]}

    def write(self, path: str | Path) -> None:
        atomic_write_json(path, self.to_dict(), indent=None)


def poses_dict(K: np.ndarray, width: int, height: int, views: list[tuple[str, np.ndarray]]) -> dict:
    """poses.json (DESIGN.md native form): shared ``K``/size, one entry per ``(image, camera_to_world)``."""
    return {
        "K": np.asarray(K, float).tolist(),
        "width": int(width),
        "height": int(height),
        "views": [{"image": name, "camera_to_world": np.asarray(c2w, float).tolist()} for name, c2w in views],
    }


def gt_dict(centers: np.ndarray, radii: np.ndarray, rotations: np.ndarray, kinds: list[str] | None = None) -> dict:
    """gt.json: every ellipsoid with ``id``, ``center``, ``radii``, ``rotation`` (and ``kind`` when given)."""
    ells = []
    for i in range(len(centers)):
        e = {"id": i, "center": np.asarray(centers[i], float).tolist(), "radii": np.asarray(radii[i], float).tolist(),
             "rotation": np.asarray(rotations[i], float).tolist()}
        if kinds is not None:
            e["kind"] = kinds[i]
        ells.append(e)
    return {"units": "m", "ellipsoids": ells}
