"""The qualitative figure of the tables: the same test images with each method's ellipses.

One row per evaluated method (the paper's row order), one column per picked test image (evenly
spaced over the split); predicted whole-object ellipses with score >= ``SCORE_THRESHOLD`` in
yellow over the ground truth in thin cyan, each method's name in its first tile.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from .coco_io import write_png_atomic
from .contact_sheet import draw_ellipse, tile_grid
from .table_rows import ROWS, row_by_key

SCORE_THRESHOLD = 0.5
PRED_COLOR = (255, 40, 220)
GT_COLOR = (0, 200, 255)


def qualitative_figure(rows: dict[str, dict], runs: Path, set_path: Path, out: Path, n_images: int = 5,
                       scale: int = 2) -> bool:
    """Write the figure to ``out``; ``False`` (nothing written) when the predictions or images are missing."""
    keys = [r.key for r in ROWS if r.key in rows and (runs / r.key / "test_predictions.json").is_file()]
    if not keys or not set_path.is_file():
        return False
    from detector.coco_format import read_ellipse_coco_set

    coco = read_ellipse_coco_set(set_path, need_images=True)
    images = [{"id": im.id, "file_name": im.file_name} for im in coco.images]
    picks = [images[int(k)] for k in np.round(np.linspace(0, len(images) - 1, n_images + 2)[1:-1]).astype(int)]
    gt: dict[int, list] = {}
    for a in coco.annotations:
        gt.setdefault(a.image_id, []).append(a.raw["ellipse"])
    rgb = {}
    for im in picks:
        bgr = cv2.imread(str(set_path.parent / im["file_name"]), cv2.IMREAD_COLOR)
        if bgr is None:
            return False
        rgb[im["id"]] = bgr[..., ::-1]
    tiles = []
    for key in keys:
        preds: dict[int, list] = {}
        for p in json.loads((runs / key / "test_predictions.json").read_text()):
            if p["score"] >= SCORE_THRESHOLD:
                preds.setdefault(p["image_id"], []).append(p["ellipse"])
        for j, im in enumerate(picks):
            big = cv2.resize(np.ascontiguousarray(rgb[im["id"]]), None, fx=scale, fy=scale,
                             interpolation=cv2.INTER_NEAREST)
            for e in gt.get(im["id"], []):
                draw_ellipse(big, e, scale, GT_COLOR, 1)
            for e in preds.get(im["id"], []):
                draw_ellipse(big, e, scale, PRED_COLOR, 1)
            if j == 0:
                name = row_by_key(key).label
                cv2.putText(big, name, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 3, cv2.LINE_AA)
                cv2.putText(big, name, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (255, 255, 255), 1, cv2.LINE_AA)
            tiles.append(big)
    write_png_atomic(out, tile_grid(tiles, len(picks)), compression=9)
    return True
