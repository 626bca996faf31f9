"""Fit the refinement from the input image's pixels (detector.pixel_refinement) on a frozen detector.

    .venv/bin/python scripts/fit_pixel_refiner.py --weights detector/weights/fruit.safetensors \
        --train-set data/pix512/train/annotations.json --train-set data/pixdr512/train/annotations.json \
        --val-set data/pix512/val/annotations.json --cache-dir runs/pixref/cache --out runs/pixref/fruit.safetensors

Each training image (enlarged F times first for a set given as ``ANNOTATIONS@F``: real photos of small
fruit then reach the reduced working scales where the head runs) is run through the frozen detector as
``EllipseDetector.predict`` runs it (the
automatic scale, the model's second-stage heads, no pixel refiner). Each final detection whose
ellipse's box overlaps a GT ellipse's box at IoU >= 0.4 is a sample, with that GT as its target; box-only
GT (Pear640) gives none. A fresh :class:`detector.heads.PixelRefinerHead` is fitted on the samples
(:func:`detector.pixel_refinement.fit_pixel_refiner`: jittered and mirrored detections, each set carrying
the same total weight or those of ``--set-weights``). The output is the input model with
``pixel_refiner_head`` on and the fitted head; every other tensor and the rest of its config are kept.

``--val-set`` prints, per validation set, over the detections with a target at a working scale where the
head runs (and over all): the median centre error over the GT's mean radius, the mean ellipse-box IoU and
the mean angle error of the elongated GT (a / b >= 1.15), before and after (one pass of the head, and
the mirror-averaged pair that ``EllipseDetector.predict`` runs). ``--cache-dir`` keeps each set's
collected detections (keyed by the detector's tensors, less any pixel refiner, and the annotations), so
a refit is quick. Use training sets only for fitting: validation splits judge the result.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from detector.augment import resize_affine, transform_known_ellipses  # noqa: E402
from detector.dataset import read_ellipse_coco  # noqa: E402
from detector.ellipse_refinement import best_gt_ellipse  # noqa: E402
from detector.heads import PixelRefinerHead  # noqa: E402
from detector.image_io import read_image_rgb  # noqa: E402
from detector.inference import EllipseDetector  # noqa: E402
from detector.pixel_refinement import (CROP_PX, PixelRefinerSamples, applies_at, crop_frames,  # noqa: E402
                                       fit_pixel_refiner, image_pyramid, refine_with_pixels)
from detector.set_weights import parse_set_weights  # noqa: E402
from detector.weights_io import LoadedWeights, load_weights, save_weights  # noqa: E402
from quadric_slam.detection_metrics import paired_box_iou  # noqa: E402
from quadric_slam.ellipse import ellipse_bbox  # noqa: E402
from quadric_slam.errors import InputError, run_command  # noqa: E402
from quadric_slam.scene_io import file_sha256  # noqa: E402

#: bumped when the collected samples change meaning, so older cache files are not read
#: (2: keyed by :func:`detector_fingerprint`, not by the weights file's bytes)
CACHE_VERSION = 2
#: a GT at least this elongated (a / b) counts in the angle error
ELONGATED_RATIO = 1.15


def parse_set(text: str) -> tuple[str, float]:
    """``--train-set ANNOTATIONS[@FACTOR]``: the path and the factor its images are enlarged by (default 1)."""
    path, sep, factor = text.rpartition("@")
    if not sep:
        return text, 1.0
    try:
        f = float(factor)
    except ValueError:
        return text, 1.0
    if not 1.0 <= f <= 8.0:
        raise InputError(text, None, None, f"the enlargement after '@' must be in [1, 8], got {factor!r}")
    return path, f


def load_image(path: str | Path, factor: float) -> np.ndarray:
    """The RGB image, enlarged by ``factor`` (bicubic) when it is over 1."""
    image = read_image_rgb(path)
    if factor == 1.0:
        return image
    h, w = image.shape[:2]
    return cv2.resize(image, (int(round(w * factor)), int(round(h * factor))), interpolation=cv2.INTER_CUBIC)


def collect(det: EllipseDetector, annotations: str, factor: float, max_images: int | None) -> tuple[list[str], dict]:
    """Run ``det`` on each image of ``annotations`` (enlarged by ``factor``); the image paths and the
    sample arrays (in the enlarged images' pixels)."""
    records = read_ellipse_coco(annotations, require_ellipse=False)[:max_images]
    paths, idx, ell, gt, scales = [], [], [], [], []
    for rec in records:
        image = load_image(rec.path, factor)
        gt_ellipses = rec.ellipses
        if factor != 1.0:
            gt_ellipses = transform_known_ellipses(rec.ellipses, resize_affine(rec.width, rec.height, image.shape[1],
                                                                               image.shape[0]))
        out = det.predict([image])[0]
        best = best_gt_ellipse(out["ellipses"], gt_ellipses)
        ok = best >= 0
        if not ok.any():
            continue
        idx.append(np.full(int(ok.sum()), len(paths)))
        paths.append(str(rec.path))
        ell.append(out["ellipses"][ok])
        gt.append(gt_ellipses[best[ok]])
        scales.append(np.full(int(ok.sum()), float(out["scale"])))
    cat = (lambda xs, k: np.concatenate(xs) if xs else np.zeros((0, k)))
    return paths, {"image_index": cat(idx, 0).astype(int).reshape(-1), "ellipses": cat(ell, 5),
                   "gt": cat(gt, 5), "scales": cat(scales, 0).reshape(-1)}


def detector_fingerprint(weights: LoadedWeights) -> str:
    """sha256 of what the collection depends on: every tensor but the pixel refiner's (collection runs
    without it) and the config less ``pixel_refiner_head``. A refit from a model that already has a
    pixel refiner thus reads the samples cached for the same model without one."""
    h = hashlib.sha256()
    for k in sorted(weights.state_dict):
        if not k.startswith("pixel_refiner."):
            v = weights.state_dict[k]
            h.update(f"{k}|{v.dtype}|{tuple(v.shape)}|".encode())
            h.update(v.contiguous().view(-1).view(torch.uint8).numpy().tobytes())
    config = {k: v for k, v in dataclasses.asdict(weights.config).items() if k != "pixel_refiner_head"}
    h.update(json.dumps(config, sort_keys=True, default=str).encode())
    return h.hexdigest()


def samples_for(det: EllipseDetector, spec: str, max_images: int | None, cache: Path | None,
                detector_key: str) -> PixelRefinerSamples:
    """The samples of ``spec`` (``ANNOTATIONS[@FACTOR]``), from ``cache`` when it has them."""
    annotations, factor = parse_set(spec)
    text = f"{CACHE_VERSION}|{detector_key}|{Path(annotations).resolve()}|{file_sha256(annotations)}|{max_images}"
    key = hashlib.sha256((text + (f"|{factor}" if factor != 1.0 else "")).encode()).hexdigest()[:16]
    file = cache / f"pixref_{Path(annotations).parent.name}_{key}.npz" if cache else None
    if file is not None and file.exists():
        z = np.load(file)
        paths = json.loads(str(z["paths"]))
        arrays = {k: z[k] for k in ("image_index", "ellipses", "gt", "scales")}
    else:
        paths, arrays = collect(det, annotations, factor, max_images)
        if file is not None:
            cache.mkdir(parents=True, exist_ok=True)
            tmp = file.with_suffix(".tmp.npz")
            np.savez(tmp, paths=json.dumps(paths), **arrays)
            tmp.replace(file)
    # per image, the smallest crop factor of its samples (crop px per input px), with room for the jitter
    min_factor = np.full(len(paths), np.inf)
    np.minimum.at(min_factor, arrays["image_index"], CROP_PX / crop_frames(arrays["ellipses"])[:, 2])
    pyramids = [image_pyramid(load_image(p, factor), 0.7 * float(f)) for p, f in zip(paths, min_factor)]
    return PixelRefinerSamples(pyramids, **arrays)


def angle_error_deg(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    return np.degrees(np.abs(np.mod(pred[:, 4] - gt[:, 4] + np.pi / 2, np.pi) - np.pi / 2))


def summary(before: np.ndarray, after: np.ndarray, gt: np.ndarray) -> str:
    r = np.sqrt(gt[:, 2] * gt[:, 3])
    elong = gt[:, 2] >= ELONGATED_RATIO * gt[:, 3]
    gt_box = ellipse_bbox(gt)
    parts = [f"{len(gt)} detections"]
    for name, e in (("before", before), ("after", after)):
        c = np.median(np.linalg.norm(e[:, :2] - gt[:, :2], axis=1) / r)
        iou = np.mean(paired_box_iou(ellipse_bbox(e), gt_box))
        text = f"{name}: centre {c:.3f} r, box IoU {iou:.3f}"
        if elong.any():
            ang = angle_error_deg(e[elong], gt[elong])
            text += f", angle of {int(elong.sum())} elongated: mean {ang.mean():.1f} median {np.median(ang):.1f} deg"
        parts.append(text)
    return "; ".join(parts)


def report(head: PixelRefinerHead, s: PixelRefinerSamples, mirror: bool) -> str:
    after = s.ellipses.copy()
    for k, pyr in enumerate(s.pyramids):
        rows = np.flatnonzero(s.image_index == k)
        after[rows] = refine_with_pixels(head, pyr[0], s.ellipses[rows], mirror=mirror)
    runs = np.array([applies_at(float(x)) for x in s.scales], bool)
    text = f"where it runs (scale <= limit): {summary(s.ellipses[runs], after[runs], s.gt[runs])}" if runs.any() else ""
    return text + f"\n    all scales: {summary(s.ellipses, after, s.gt)}"


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(max(1, args.threads))
    weights = load_weights(args.weights)
    config = weights.config
    if config.image_size != 0:
        raise InputError(str(args.weights), None, "model.image_size",
                         "the pixel refiner is fitted on native-scale models")
    set_weights = parse_set_weights(args.set_weights, len(args.train_set))  # checked before the long collection
    det = EllipseDetector.load(args.weights, device="cpu")
    det.model.pixel_refiner = None  # samples are the detections without it
    sha = file_sha256(args.weights)
    fingerprint = detector_fingerprint(weights)
    cache = Path(args.cache_dir) if args.cache_dir else None
    sets = []
    for path in args.train_set:
        s = samples_for(det, path, args.max_images, cache, fingerprint)
        print(f"{path}: {len(s)} samples from {len(s.pyramids)} images", file=sys.stderr)
        sets.append(s)
    vals = [(path, samples_for(det, path, args.max_images, cache, fingerprint)) for path in args.val_set or []]
    if args.collect_only:
        return 0
    if not sum(len(s) for s in sets):
        raise InputError(", ".join(args.train_set), None, None, "no detection overlaps a GT ellipse: nothing to fit")
    head = PixelRefinerHead()
    losses = fit_pixel_refiner(head, [s for s in sets if len(s)], epochs=args.epochs, lr=args.lr,
                               batch_size=args.batch_size, seed=args.seed,
                               set_weights=[w for w, s in zip(set_weights, sets) if len(s)],
                               log=lambda m: print(m, file=sys.stderr, flush=True))
    state = {k: v for k, v in weights.state_dict.items() if not k.startswith("pixel_refiner.")}
    dtype = state["roi_heads.ellipse_head.cls_score.weight"].dtype
    for k, v in head.state_dict().items():
        state[f"pixel_refiner.{k}"] = v.to(dtype) if v.is_floating_point() else v
    meta = {**weights.metadata, "pixel_refiner_fit": {
        "from": str(args.weights), "from_sha256": sha, "train_sets": list(args.train_set),
        "samples": [len(s) for s in sets], "set_weights": set_weights, "epochs": args.epochs, "lr": args.lr,
        "batch_size": args.batch_size, "seed": args.seed, "epoch_losses": [round(v, 5) for v in losses],
        "command": "python scripts/fit_pixel_refiner.py " + " ".join(sys.argv[1:])}}
    save_weights(args.out, state, dataclasses.replace(config, pixel_refiner_head=True), meta)
    print(f"wrote {args.out} (pixel refiner fitted on {sum(len(s) for s in sets)} detections)")
    for path, s in vals:
        for mirror in (False, True):
            print(f"{path}{' (mirror-averaged, as predict runs it)' if mirror else ' (one pass)'}: "
                  f"{report(head, s, mirror)}")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--weights", required=True, help="a native-scale Ellipse R-CNN weights file")
    p.add_argument("--train-set", action="append", required=True,
                   help="COCO+ellipse annotations (repeatable); ANNOTATIONS@F enlarges its images F times first "
                        "(bicubic), so that photos of small fruit are detected at a reduced working scale")
    p.add_argument("--val-set", action="append", default=None,
                   help="validation annotations to report on (ANNOTATIONS@F as for --train-set)")
    p.add_argument("--out", help="the weights file to write (with its .json)")
    p.add_argument("--epochs", type=int, default=8, help="passes over the samples (default 8)")
    p.add_argument("--lr", type=float, default=2e-3, help="peak AdamW learning rate (default 2e-3)")
    p.add_argument("--batch-size", type=int, default=128)
    p.add_argument("--set-weights", help="the relative total weight of each --train-set, comma-separated")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cache-dir", help="keep each set's collected detections here")
    p.add_argument("--collect-only", action="store_true", help="collect (into --cache-dir) and stop")
    p.add_argument("--max-images", type=int, default=None, help="use at most this many images of each set")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    args = p.parse_args(argv)
    if not args.collect_only and not args.out:
        p.error("--out is required unless --collect-only")
    if args.collect_only and not args.cache_dir:
        p.error("--collect-only needs --cache-dir")
    return run_command("fit_pixel_refiner", lambda: run(args), error_prefix="fit_pixel_refiner: error: ")


if __name__ == "__main__":
    raise SystemExit(main())
