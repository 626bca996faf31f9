"""SOE: synthetic occluded ellipses (paper Sec. V-A, Fig. 7).

``python -m eval generate-soe --out DIR [--train 15000] [--test 1500] [--val 500] [--seed 0] [--workers 1]``

Each 128 x 128 image holds a cluster of ellipses that occlude each other
(drawing order gives the occlusion), random triangles drawn on top as further
occluders, ellipse colours in one shared tone per image, over procedural
clutter (:func:`eval.textures.clutter_background`, standing in for the paper's
Pascal images, which are not available here).

The paper draws ellipses "from the distribution of [dSprites]" parameterised by
the size scale ``k``, the centre translation ``t_xy``, the axes ratio ``r_ab`` and
the visibility ratio ``r_o``; Fig. 7 is missing, so the ranges are ours:

- **size scale** ``k ~ U[0.5, 1]``: semi-major axis ``a = 24 k`` px (12-24 px);
- **axes ratio** ``r_ab = b / a ~ U[0.45, 0.9]``; angle ``theta ~ U(-pi/2, pi/2]``;
- **centre translation** ``t_xy ~ U[-26, 26]^2`` px from the cluster centre, which
  is the image centre ``(63.5, 63.5)`` moved by ``U[-10, 10]^2`` px; an ellipse is
  resampled until it lies wholly inside the image (so r_o is about occlusion only);
- **count**: 5-10 ellipses sampled, 1-3 random triangles on top (vertices 8-30 px
  from a centroid within 40 px of the cluster centre);
- **visibility** ``r_o = visible pixels / whole-ellipse pixels`` must lie in
  ``[0.3, 0.6]`` for every ellipse that is drawn: repeatedly, the least visible
  ellipse under 0.3 is removed (not drawn at all, so no unannotated fragments
  remain), and the most visible one over 0.6 gets a triangle aimed at it (up to
  20 random tries for one that brings it into range without pushing another
  under 0.3; if none works the ellipse is removed). An image that ends with no
  ellipse is sampled again.
- **colours**: one tone per image (hue ~ U[0, 1], saturation 0.35-0.9, value
  0.45-0.95), each ellipse's hue within N(0, 0.03) of it and saturation/value
  within N(0, 0.08), shaded by a linear gradient (+-15 %) and a little noise;
  triangles take any colour.

Ellipses are rasterised by the implicit equation at pixel centres (the same test
as ``quadric_slam.iou.rasterize_ellipse``), so the annotation is exact: without
occluders, an ellipse's mask is ``rasterize_ellipse`` of its annotation minus
the ellipses drawn above it. Annotations as in :mod:`eval.coco_io`.
Every image is seeded from ``(seed, split, index)``: the bytes do not depend on
the worker count.
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from multiprocessing import Pool
from pathlib import Path

import numpy as np
from tqdm import tqdm

from quadric_slam.ellipse import ellipse_bbox, normalize_ellipses

from .coco_io import CocoBuilder, object_annotations, rasterized_ellipse_masks, to_uint8, write_png_atomic
from .textures import clutter_background, hsv_color

IMAGE_SIZE = 128
VISIBILITY_RANGE = (0.3, 0.6)
SPLIT_STREAM = {"train": 11, "test": 12, "val": 13}  # val: training-time validation, never the test split


@dataclass
class SoeLayout:
    """One SOE image's content, in drawing order (later items occlude earlier ones)."""

    ellipses: np.ndarray  # (N, 5) whole ellipses, normalised
    triangles: np.ndarray  # (T, 3, 2) vertices (u, v) in pixels, drawn after all ellipses
    ellipse_colors: np.ndarray  # (N, 3) RGB in [0, 1]
    triangle_colors: np.ndarray  # (T, 3)
    size: int = IMAGE_SIZE


def triangle_masks(triangles: np.ndarray, size: int) -> np.ndarray:
    """Boolean masks ``(T, H, W)``: pixel centres inside or on each triangle (edge-function test)."""
    t = np.asarray(triangles, float).reshape(-1, 3, 2)
    u = np.arange(size, dtype=float)[None, None, :]
    v = np.arange(size, dtype=float)[None, :, None]
    signs = []
    for k in range(3):
        a, b = t[:, k], t[:, (k + 1) % 3]
        signs.append((b[:, 0] - a[:, 0])[:, None, None] * (v - a[:, 1][:, None, None])
                     - (b[:, 1] - a[:, 1])[:, None, None] * (u - a[:, 0][:, None, None]))
    s = np.stack(signs)
    return np.all(s >= 0, axis=0) | np.all(s <= 0, axis=0)


def label_buffer(ellipse_masks: np.ndarray, tri_masks: np.ndarray) -> np.ndarray:
    """Id buffer ``(H, W)``: index of the topmost ellipse, -2 under a triangle, -1 background."""
    h, w = ellipse_masks.shape[1:] if len(ellipse_masks) else tri_masks.shape[1:]
    ids = np.full((h, w), -1, np.int32)
    for i, m in enumerate(ellipse_masks):
        ids[m] = i
    for m in tri_masks:
        ids[m] = -2
    return ids


def _visibility(ids: np.ndarray, whole_counts: np.ndarray) -> np.ndarray:
    visible = np.bincount(ids[ids >= 0].ravel(), minlength=len(whole_counts))[: len(whole_counts)]
    return visible / np.maximum(whole_counts, 1)


def _sample_ellipse(rng: np.random.Generator, center: np.ndarray, size: int) -> np.ndarray:
    for _ in range(50):
        k = rng.uniform(0.5, 1.0)  # size scale
        a = 24.0 * k
        b = a * rng.uniform(0.45, 0.9)  # axes ratio r_ab
        theta = rng.uniform(-np.pi / 2, np.pi / 2)
        c = center + rng.uniform(-26, 26, 2)  # centre translation t_xy
        e = normalize_ellipses(np.array([c[0], c[1], a, b, theta]))
        box = ellipse_bbox(e)
        if box[0] >= 0.5 and box[1] >= 0.5 and box[2] <= size - 1.5 and box[3] <= size - 1.5:
            return e
    return normalize_ellipses(np.array([(size - 1) / 2, (size - 1) / 2, 14.0, 9.0, 0.0]))


def _random_triangle(rng: np.random.Generator, centroid: np.ndarray, r_lo: float, r_hi: float) -> np.ndarray:
    ang = np.sort(rng.uniform(0, 2 * np.pi, 3))
    r = rng.uniform(r_lo, r_hi, 3)
    return centroid + np.stack([r * np.cos(ang), r * np.sin(ang)], axis=1)


def sample_soe_layout(rng: np.random.Generator, size: int = IMAGE_SIZE) -> SoeLayout:
    """Sample one SOE image's ellipses and triangles with every r_o in VISIBILITY_RANGE (see module docstring)."""
    lo, hi = VISIBILITY_RANGE
    while True:
        center = np.full(2, (size - 1) / 2) + rng.uniform(-10, 10, 2)
        ellipses = np.stack([_sample_ellipse(rng, center, size) for _ in range(int(rng.integers(5, 11)))])
        triangles = [_random_triangle(rng, center + rng.uniform(-40, 40, 2), 8, 30)
                     for _ in range(int(rng.integers(1, 4)))]
        emasks = rasterized_ellipse_masks(ellipses, size, size)
        tmasks = list(triangle_masks(np.array(triangles), size))
        for _round in range(60):
            whole = emasks.sum(axis=(1, 2))
            r_o = _visibility(label_buffer(emasks, np.array(tmasks).reshape(-1, size, size)), whole)
            if len(r_o) and r_o.min() < lo:
                drop = int(np.argmin(r_o))
            elif len(r_o) and r_o.max() > hi:
                i = int(np.argmax(r_o))
                e = ellipses[i]
                drop = i
                for _try in range(20):
                    direction = rng.uniform(0, 2 * np.pi)
                    offset = e[2] * rng.uniform(0.3, 1.3) * np.array([np.cos(direction), np.sin(direction)])
                    tri = _random_triangle(rng, e[:2] + offset, 0.6 * e[2], 1.5 * e[2])
                    tm = triangle_masks(tri[None], size)[0]
                    r_new = _visibility(label_buffer(emasks, np.array(tmasks + [tm])), whole)
                    others = np.delete(r_new, i)
                    if lo <= r_new[i] <= hi and (len(others) == 0 or others.min() >= lo):
                        triangles.append(tri)
                        tmasks.append(tm)
                        drop = None
                        break
                if drop is None:
                    continue
            else:
                break
            keep = np.arange(len(ellipses)) != drop
            ellipses, emasks = ellipses[keep], emasks[keep]
        else:
            continue  # did not settle: sample afresh
        if len(ellipses):
            break
    h0, s0, v0 = rng.uniform(0, 1), rng.uniform(0.35, 0.9), rng.uniform(0.45, 0.95)
    ecol = np.stack([hsv_color(h0 + rng.normal(0, 0.03), s0 + rng.normal(0, 0.08), v0 + rng.normal(0, 0.08))
                     for _ in ellipses])
    tcol = np.stack([hsv_color(rng.uniform(), rng.uniform(0, 0.9), rng.uniform(0.1, 1.0))
                     for _ in triangles]).reshape(-1, 3)
    return SoeLayout(ellipses, np.array(triangles).reshape(-1, 3, 2), ecol, tcol, size)


def sample_separated_layout(rng: np.random.Generator, size: int = IMAGE_SIZE) -> SoeLayout:
    """Fig. 7's *unoccluded* case: 1-4 ellipses of the same distribution (centres anywhere in the
    image), each resampled until it overlaps no other (pixel masks disjoint) and lies wholly in
    the image; no triangles, so every r_o is 1."""
    while True:
        ellipses, masks = [], []
        for _ in range(int(rng.integers(1, 5))):
            for _try in range(30):
                e = _sample_ellipse(rng, rng.uniform(34, size - 35, 2), size)
                m = rasterized_ellipse_masks(e[None], size, size)[0]
                if not any((m & other).any() for other in masks):
                    ellipses.append(e)
                    masks.append(m)
                    break
        if ellipses:
            break
    ellipses = np.stack(ellipses)
    h0, s0, v0 = rng.uniform(0, 1), rng.uniform(0.35, 0.9), rng.uniform(0.45, 0.95)
    ecol = np.stack([hsv_color(h0 + rng.normal(0, 0.03), s0 + rng.normal(0, 0.08), v0 + rng.normal(0, 0.08))
                     for _ in ellipses])
    return SoeLayout(ellipses, np.zeros((0, 3, 2)), ecol, np.zeros((0, 3)), size)


LAYOUTS = {"occluded": sample_soe_layout, "separated": sample_separated_layout}


def render_soe(layout: SoeLayout, rng: np.random.Generator, occluders: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """``(rgb uint8 (H, W, 3), id buffer (H, W))`` of a layout; ``occluders=False`` leaves the triangles out."""
    n = layout.size
    img = clutter_background(rng, n, n)
    emasks = rasterized_ellipse_masks(layout.ellipses, n, n)
    tmasks = triangle_masks(layout.triangles, n) if occluders and len(layout.triangles) else np.zeros((0, n, n), bool)
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float32)
    for i, m in enumerate(emasks):
        e = layout.ellipses[i]
        ang = rng.uniform(0, 2 * np.pi)
        grad = ((xx - e[0]) * np.cos(ang) + (yy - e[1]) * np.sin(ang)) / e[2]  # about [-1, 1] over the ellipse
        shade = 1.0 + 0.15 * grad + 0.03 * rng.standard_normal((n, n)).astype(np.float32)
        img[m] = layout.ellipse_colors[i] * shade[m][:, None]
    for k, m in enumerate(tmasks):
        tex = 1.0 + 0.08 * rng.standard_normal((n, n)).astype(np.float32)
        img[m] = layout.triangle_colors[k] * tex[m][:, None]
    img = img + 0.015 * rng.standard_normal(img.shape).astype(np.float32)
    return to_uint8(np.clip(img, 0, 1)), label_buffer(emasks, tmasks)


def _render_image(task: tuple) -> dict:
    """Worker: render image ``index`` of a split, write its PNG, return its COCO annotations."""
    out_dir, split, seed, index, layout_name = task
    rng = np.random.default_rng([int(seed), SPLIT_STREAM[split], int(index)])
    layout = LAYOUTS[layout_name](rng)
    rgb, ids = render_soe(layout, rng)
    name = f"images/{index:06d}.png"
    write_png_atomic(Path(out_dir) / name, rgb)
    return {"file_name": name, "annotations": object_annotations(ids, layout.ellipses)}


def generate_soe_split(out_dir: str | Path, split: str, n_images: int, seed: int, workers: int = 1,
                       layout: str = "occluded") -> dict:
    """Render ``n_images`` SOE images into ``out_dir`` (``images/`` + ``annotations.json``);
    ``layout``: "occluded" (the SOE set) or "separated" (Fig. 7's unoccluded ellipses)."""
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {tuple(LAYOUTS)}, got {layout!r}")
    out_dir = Path(out_dir)
    tasks = [(str(out_dir), split, seed, i, layout) for i in range(n_images)]
    coco = CocoBuilder(f"SOE ({split}), seed {seed}" if layout == "occluded"
                       else f"SOE {layout} ({split}), seed {seed}")
    if workers <= 1:
        results = map(_render_image, tasks)
        pool = None
    else:
        pool = Pool(workers)
        results = pool.imap(_render_image, tasks, chunksize=8)
    try:
        for rec in tqdm(results, total=len(tasks), desc=f"SOE {split}", unit="img", file=sys.stderr):
            coco.add_image(rec["file_name"], IMAGE_SIZE, IMAGE_SIZE, rec["annotations"])
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    coco.write(out_dir / "annotations.json")
    return coco.to_dict()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m eval generate-soe", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="output folder (gets train/, test/ and val/)")
    p.add_argument("--train", type=int, default=15000, help="training images")
    p.add_argument("--test", type=int, default=1500, help="test images")
    p.add_argument("--val", type=int, default=500, help="validation images, watched during training (0: none)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the whole set (default 0)")
    p.add_argument("--workers", type=int, default=1, help="processes rendering in parallel (default 1)")
    p.add_argument("--layout", choices=tuple(LAYOUTS), default="occluded",
                   help="occluded: the SOE set; separated: Fig. 7's unoccluded ellipses")
    args = p.parse_args(argv)
    if min(args.train, args.test, args.val, args.seed) < 0 or args.workers < 1:
        p.error("--train/--test/--val/--seed must be >= 0 and --workers >= 1")
    for split, n in (("train", args.train), ("test", args.test), ("val", args.val)):
        if n:
            generate_soe_split(Path(args.out) / split, split, n, args.seed, args.workers, args.layout)
    return 0


if __name__ == "__main__":
    sys.exit(main())
