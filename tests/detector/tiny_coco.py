"""A tiny COCO+ellipse set written by the tests: coloured ellipses on a textured background.

Objects are drawn in order (later ones occlude earlier ones); each annotation's
``segmentation`` is the visible mask (RLE), ``bbox`` its box (pixel centres at
integers: ``x = u_min - 0.5``), ``ellipse`` the whole object.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
from pycocotools import mask as mask_utils

from quadric_slam.iou import rasterize_ellipse

SIZE = 128


def random_ellipses(rng: np.random.Generator, n: int) -> np.ndarray:
    out = []
    while len(out) < n:
        a, b = rng.uniform(15, 24), rng.uniform(10, 15)
        e = np.array([rng.uniform(30, 98), rng.uniform(30, 98), a, b, rng.uniform(-1.5, 1.5)])
        if all(np.hypot(*(e[:2] - o[:2])) > 30 for o in out):
            out.append(e)
    return np.array(out)


def render_scene(rng: np.random.Generator, ellipses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RGB uint8 image and the visible masks (N, H, W) of ``ellipses`` drawn in order."""
    img = (rng.normal(90, 12, (SIZE, SIZE, 3))).clip(0, 255)
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 1.5)
    full = (np.stack([rasterize_ellipse(e, SIZE, SIZE) for e in ellipses]) if len(ellipses)
            else np.zeros((0, SIZE, SIZE), bool))
    visible = full.copy()
    for k in range(len(ellipses)):
        visible[:k] &= ~full[k]
        color = np.array([220.0, 60 + 40 * (k % 3), 40.0])
        img[full[k]] = color
    return img.clip(0, 255).astype(np.uint8), visible


def visible_box(mask: np.ndarray) -> list[float]:
    rows, cols = np.nonzero(mask.any(axis=1))[0], np.nonzero(mask.any(axis=0))[0]
    return [float(cols[0]) - 0.5, float(rows[0]) - 0.5, float(cols[-1] - cols[0] + 1), float(rows[-1] - rows[0] + 1)]


def write_tiny_coco(folder: str | Path, n_images: int, seed: int = 0, objects=(1, 2), empty_images: int = 0,
                    masks: bool = True) -> Path:
    """Write ``folder/annotations.json`` + ``folder/images/*.png``; returns the annotations path."""
    folder = Path(folder)
    (folder / "images").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    images, anns = [], []
    for i in range(n_images + empty_images):
        n = 0 if i >= n_images else int(rng.integers(objects[0], objects[1] + 1))
        ells = random_ellipses(rng, n)
        img, vis = render_scene(rng, ells)
        name = f"images/img_{i:03d}.png"
        cv2.imwrite(str(folder / name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        images.append({"id": i + 1, "file_name": name, "width": SIZE, "height": SIZE})
        for k, e in enumerate(ells):
            if vis[k].sum() < 20:
                continue
            ann = {"id": len(anns) + 1, "image_id": i + 1, "category_id": 1, "bbox": visible_box(vis[k]),
                   "area": float(vis[k].sum()), "iscrowd": 0, "ellipse": [float(v) for v in e],
                   "visibility": float(vis[k].sum() / rasterize_ellipse(e, SIZE, SIZE).sum())}
            if masks:
                rle = mask_utils.encode(np.asfortranarray(vis[k].astype(np.uint8)))
                ann["segmentation"] = {"size": [SIZE, SIZE], "counts": rle["counts"].decode("ascii")}
            anns.append(ann)
    path = folder / "annotations.json"
    path.write_text(json.dumps({"images": images, "annotations": anns,
                                "categories": [{"id": 1, "name": "object"}]}))
    return path
