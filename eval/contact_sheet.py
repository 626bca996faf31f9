"""Contact sheet: a grid of dataset samples with their ground truth drawn on.

``python -m eval contact-sheet --set DIR/test/annotations.json --out sheet.png [--n 16] [--cols 4] [--scale 2]
[--seed 0]``

Each tile is one image of the COCO+ellipse set, upscaled ``--scale`` times
(nearest neighbour), with every annotation's whole ellipse (``ellipse``) in
yellow and its visible box (``bbox``) in cyan. Images are picked evenly over the
set (``--seed`` > 0 picks a random sample instead).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from quadric_slam.errors import InputError, run_command

from .coco_io import write_png_atomic

ELLIPSE_COLOR = (255, 230, 0)  # RGB yellow: the whole object
BOX_COLOR = (0, 220, 255)  # RGB cyan: the visible box
SHIFT = 4  # sub-pixel bits for cv2 drawing


def _to_canvas(x: float, scale: int) -> float:
    """Pixel-centre coordinate in the source image to the upscaled canvas (pixel centres at integers)."""
    return (x + 0.5) * scale - 0.5


def draw_annotations(rgb: np.ndarray, annotations: list[dict], scale: int = 3) -> np.ndarray:
    """The image upscaled by ``scale`` with each annotation's whole ellipse and visible box drawn (RGB uint8)."""
    big = cv2.resize(rgb, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    f = 1 << SHIFT
    for ann in annotations:
        x, y, w, h = ann["bbox"]
        # the box's edges are pixel edges: source pixel u spans canvas columns u*scale .. (u+1)*scale - 1
        p0 = (int(round((x + 0.5) * scale * f)), int(round((y + 0.5) * scale * f)))
        p1 = (int(round(((x + w + 0.5) * scale - 1) * f)), int(round(((y + h + 0.5) * scale - 1) * f)))
        cv2.rectangle(big, p0, p1, BOX_COLOR, 1, cv2.LINE_AA, SHIFT)
        if "ellipse" in ann:
            draw_ellipse(big, ann["ellipse"], scale, ELLIPSE_COLOR)
    return big


def draw_ellipse(canvas: np.ndarray, ellipse, scale: int, color, thickness: int = 1) -> None:
    """Draw ``(cx, cy, a, b, theta)`` (source pixels, rad) on a canvas upscaled ``scale`` times, in place."""
    f = 1 << SHIFT
    cx, cy, a, b, theta = (float(v) for v in ellipse)
    center = (int(round(_to_canvas(cx, scale) * f)), int(round(_to_canvas(cy, scale) * f)))
    axes = (int(round(a * scale * f)), int(round(b * scale * f)))
    cv2.ellipse(canvas, center, axes, float(np.degrees(theta)), 0, 360, color, thickness, cv2.LINE_AA, SHIFT)


def tile_grid(tiles: list[np.ndarray], cols: int, pad: int = 4) -> np.ndarray:
    """Equal-size RGB tiles in a white grid of ``cols`` columns, row by row."""
    th, tw = tiles[0].shape[:2]
    rows = (len(tiles) + cols - 1) // cols
    sheet = np.full((rows * (th + pad) + pad, cols * (tw + pad) + pad, 3), 255, np.uint8)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, cols)
        sheet[pad + r * (th + pad): pad + r * (th + pad) + th, pad + c * (tw + pad): pad + c * (tw + pad) + tw] = tile
    return sheet


def contact_sheet(set_path: str | Path, n: int = 16, cols: int = 4, scale: int = 3, seed: int = 0) -> np.ndarray:
    """The grid image (RGB uint8) of ``n`` samples of the COCO+ellipse set at ``set_path``."""
    from detector.coco_format import read_ellipse_coco_set
    from detector.dataset import records_from_set

    set_path = Path(set_path)
    coco = read_ellipse_coco_set(set_path, need_images=True, require_bbox=True, require_ellipse=False)
    images = records_from_set(coco, check_images=False)
    if not images:
        raise InputError(str(set_path), None, "images", "missing or empty")
    by_image = {im_id: [a.raw for a in anns] for im_id, anns in coco.by_image().items()}
    n = min(n, len(images))
    if seed > 0:
        picks = np.sort(np.random.default_rng(seed).choice(len(images), n, replace=False))
    else:
        picks = np.round(np.linspace(0, len(images) - 1, n)).astype(int)
    tiles = []
    for k in picks:
        rec = images[int(k)]
        bgr = cv2.imread(str(rec.path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise InputError(str(set_path), f"images[{int(k)}]", "file_name", f"cannot read image {rec.path}")
        tiles.append(draw_annotations(bgr[..., ::-1].copy(), by_image.get(rec.image_id, []), scale))
    return tile_grid(tiles, cols)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m eval contact-sheet", description=__doc__.split("\n\n")[0])
    p.add_argument("--set", required=True, help="COCO+ellipse annotations.json")
    p.add_argument("--out", required=True, help="output PNG")
    p.add_argument("--n", type=int, default=16, help="samples drawn (default 16)")
    p.add_argument("--cols", type=int, default=4, help="samples per row (default 4)")
    p.add_argument("--scale", type=int, default=2, help="pixel magnification of each sample (default 2)")
    p.add_argument("--seed", type=int, default=0, help="0: evenly spaced samples; > 0: a random sample")
    args = p.parse_args(argv)
    if args.n < 1 or args.cols < 1 or args.scale < 1:
        p.error("--n, --cols and --scale must be >= 1")

    def body() -> int:
        sheet = contact_sheet(args.set, args.n, args.cols, args.scale, args.seed)
        write_png_atomic(args.out, sheet, compression=9)
        print(f"wrote {args.out}")
        return 0

    return run_command("python -m eval contact-sheet", body)


if __name__ == "__main__":
    sys.exit(main())
