"""Synthetic COCO+ellipse sets and predictions for the metrics tests."""
from __future__ import annotations

import numpy as np


def synthetic_set(seed: int, n_images: int, size: int = 128, min_axis: float = 6.0, max_axis: float = 20.0,
                  max_gt: int = 5, n_categories: int = 1, inside: bool = True):
    """``(gt_dict, predictions_list)``: noisy copies of GT (some missed, some duplicated) plus clutter.

    With ``inside`` every ellipse (GT and predicted) lies inside the image, a
    pixel from the border, so rasterised masks are whole.
    """
    rng = np.random.default_rng(seed)
    images, anns, preds = [], [], []

    def clamp(e):
        if inside:
            room = min(e[0] - 1, size - 2 - e[0], e[1] - 1, size - 2 - e[1])
            e[2] = min(e[2], room)
            e[3] = min(e[3], e[2])
        return e

    def random_ellipse(a_lo, a_hi):
        a = rng.uniform(a_lo, a_hi)
        b = rng.uniform(0.4 * a, a)
        return clamp([float(rng.uniform(a + 1, size - a - 2)), float(rng.uniform(a + 1, size - a - 2)),
                      a, b, float(rng.uniform(-1.5, 1.5))])

    for i in range(n_images):
        iid = 10 + 3 * i  # ids need not be 0..N-1
        images.append({"id": iid, "file_name": f"imgs/view_{i:03d}.png", "width": size, "height": size})
        for _ in range(int(rng.integers(0, max_gt + 1))):
            e = random_ellipse(min_axis, max_axis)
            cat = int(rng.integers(1, n_categories + 1))
            anns.append({"id": len(anns) + 1, "image_id": iid, "category_id": cat, "ellipse": e,
                         "bbox": [e[0] - e[2], e[1] - e[2], 2 * e[2], 2 * e[2]], "visibility": 1.0})
            for _ in range(int(rng.choice([0, 1, 1, 1, 2]))):
                noise = rng.normal(0, [0.06 * e[2], 0.06 * e[2], 0.05 * e[2], 0.05 * e[3], 0.1])
                p = np.array(e) + noise
                p[2:4] = np.abs(p[2:4])
                p = clamp([float(v) for v in p])
                preds.append({"image_id": iid, "category_id": cat, "ellipse": p, "score": float(rng.uniform())})
        for _ in range(int(rng.integers(0, 3))):
            preds.append({"image_id": iid, "category_id": int(rng.integers(1, n_categories + 1)),
                          "ellipse": random_ellipse(min_axis, max_axis), "score": float(rng.uniform(0, 0.8))})
    cats = [{"id": c, "name": f"object{c}"} for c in range(1, n_categories + 1)]
    return {"images": images, "annotations": anns, "categories": cats}, preds


def write_synthetic_files(folder, seed: int, n_images: int) -> tuple:
    """:func:`synthetic_set` written as ``folder/set.json`` and ``folder/pred.json``; returns
    ``(folder, gt, preds)`` (the fixture of the metrics command's tests)."""
    import json

    gt, preds = synthetic_set(seed=seed, n_images=n_images)
    (folder / "set.json").write_text(json.dumps(gt))
    (folder / "pred.json").write_text(json.dumps(preds))
    return folder, gt, preds
