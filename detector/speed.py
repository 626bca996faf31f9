"""Inference speed of a native-scale model at camera image sizes: ``python -m detector.speed``.

``python -m detector.speed [--weights W] [--images DIR] [--sizes 640x480,1920x1080] [--repeat 3] [--threads 2]``

Each test image is a mosaic of real photos from ``--images`` (default: the Pear640 validation crops
in ``../shared/data/real``) laid side by side at their native scale until the requested size is
filled, so the fruit keep their real size (about 45 px) and the image is as busy as an orchard
photo. Prints, per size, the seconds per image of :meth:`EllipseDetector.predict` with the
automatic scale choice (probes included) and with the scale fixed at 1, the working scale
chosen, the number of tiles and detections; the median over ``--repeat`` runs after one warm-up.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from .image_io import read_image_rgb
from .inference import EllipseDetector
from .tiling import tile_grid

DEFAULT_IMAGES = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "pear640" / "val" / "images"


def mosaic(photos: list[np.ndarray], width: int, height: int) -> np.ndarray:
    """A ``height x width`` RGB image filled row by row with the photos (cut at the right and bottom)."""
    out = np.zeros((height, width, 3), np.uint8)
    y, k = 0, 0
    while y < height:
        x, row_h = 0, 0
        while x < width:
            p = photos[k % len(photos)]
            k += 1
            h, w = min(p.shape[0], height - y), min(p.shape[1], width - x)
            out[y:y + h, x:x + w] = p[:h, :w]
            x += w
            row_h = max(row_h, h)
        y += row_h
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m detector.speed", description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", default=None, help="weights (default: the shipped ones)")
    ap.add_argument("--images", default=str(DEFAULT_IMAGES), help="folder of photos for the mosaics")
    ap.add_argument("--sizes", default="640x480,1920x1080", help="comma-separated WxH sizes")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    args = ap.parse_args(argv)
    torch.set_num_threads(max(1, args.threads))
    det = EllipseDetector.load(args.weights, "cpu")
    paths = sorted(p for p in Path(args.images).iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))[:12]
    if not paths:
        print(f"error: {args.images}: no images", file=sys.stderr)
        return 2
    photos = [read_image_rgb(p) for p in paths]
    print(f"weights {det.weights_path}; {torch.get_num_threads()} threads; photos from {args.images}")
    print("| size | auto: s/image | scale chosen | fixed scale 1: s/image | tiles at scale 1 "
          "| detections (score >= 0.5) |")
    print("|---|---|---|---|---|---|")
    for size in args.sizes.split(","):
        w, h = (int(v) for v in size.lower().split("x"))
        img = mosaic(photos, w, h)
        timings = {}
        for mode in ("auto", "fixed"):
            kw = {} if mode == "auto" else {"scale": 1.0}
            det.predict([img], **kw)  # warm-up
            runs = []
            for _ in range(max(1, args.repeat)):
                t = time.perf_counter()
                out = det.predict([img], **kw)[0]
                runs.append(time.perf_counter() - t)
            timings[mode] = (float(np.median(runs)), out)
        auto_t, auto_out = timings["auto"]
        fixed_t, _ = timings["fixed"]
        n_tiles = len(tile_grid(w, h, det.config.tile_size, det.config.tile_overlap)) if det.native_scale else 1
        n_det = int((auto_out["scores"] >= 0.5).sum())
        print(f"| {w}x{h} | {auto_t:.3f} | {auto_out['scale']:.3f} | {fixed_t:.3f} | {n_tiles} | {n_det} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
