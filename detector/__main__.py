"""``python -m detector train|detect|evaluate|export``.

* ``train --data DIR --config CONFIG.json --out RUN_DIR [--resume] [--max-iters N] [--device cpu|cuda]``
  (see :mod:`detector.train`; multi-GPU: ``torchrun --nproc_per_node G -m detector train ...``)
* ``detect --images DIR --weights FILE --out DETS.json``: detections.json (DESIGN.md) for every
  png/jpg image of a folder, in sorted name order.
* ``evaluate --weights FILE --set SET/annotations.json --out PRED.json``: predictions on a COCO+ellipse
  set in the COCO results form with ``ellipse`` (and ``sigma``), for ``python -m eval metrics``.
* ``export --weights FILE --out FILE [--fp16]``: a copy of a weights file (and its JSON), with
  float16 tensors when ``--fp16`` (half the size; loading casts back to float32).

Exit status: 0 done, 2 bad input (the message names the file and field, no traceback), 1 a fault.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from quadric_slam.errors import InputError, check_output_file, positive_float, run_command

from . import flip_tta

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
PROG = "python -m detector"


def _detect(args: argparse.Namespace) -> int:
    from quadric_slam.scene_io import Detection, save_detections

    from .image_io import read_image_rgb
    from .inference import EllipseDetector
    from .records import prediction_to_detections

    folder = Path(args.images)
    if not folder.is_dir():
        raise InputError(str(folder), None, None, "no such images folder")
    paths = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not paths:
        raise InputError(str(folder), None, None, f"no images ({', '.join(IMAGE_SUFFIXES)}) in the folder")
    det = EllipseDetector.load(args.weights, args.device)
    out: dict[str, list[Detection]] = {}
    for start in range(0, len(paths), args.batch_size):
        chunk = paths[start:start + args.batch_size]
        preds = det.predict([read_image_rgb(p) for p in chunk], batch_size=args.batch_size,
                            score_thresh=args.score_thresh, scale=args.scale, fruit_px=args.fruit_px,
                            flip=args.flip_tta)
        for p, pred in zip(chunk, preds):
            out[p.name] = prediction_to_detections(pred)
    save_detections(args.out, out)
    n = sum(len(v) for v in out.values())
    print(f"{n} detections in {len(out)} images -> {args.out}")
    return 0


def predictions_for_set(det, annotations: str | Path, batch_size: int = 8, score_thresh: float | None = None,
                        scale: float | None = None, fruit_px: float | None = None, flip: bool = False) -> list[dict]:
    """COCO results (``image_id``, ``category_id`` 1, visible ``bbox`` [x, y, w, h], ``score``, ``ellipse``,
    ``sigma``)."""
    from .dataset import read_ellipse_coco
    from .image_io import read_image_rgb
    from .records import prediction_to_coco

    records = read_ellipse_coco(annotations, require_ellipse=False)
    results: list[dict] = []
    for start in range(0, len(records), batch_size):
        chunk = records[start:start + batch_size]
        preds = det.predict([read_image_rgb(r.path) for r in chunk], batch_size=batch_size, score_thresh=score_thresh,
                            scale=scale, fruit_px=fruit_px, flip=flip)
        for rec, pred in zip(chunk, preds):
            results.extend(prediction_to_coco(pred, rec.image_id))
    return results


def _evaluate(args: argparse.Namespace) -> int:
    from quadric_slam.scene_io import atomic_write_json

    from .inference import EllipseDetector

    det = EllipseDetector.load(args.weights, args.device)
    results = predictions_for_set(det, args.set, args.batch_size, args.score_thresh, args.scale, args.fruit_px,
                                  args.flip_tta)
    atomic_write_json(args.out, results)
    print(f"{len(results)} predictions -> {args.out}  "
          f"(score with: python -m eval metrics --gt {args.set} --pred {args.out})")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from .train import add_arguments

    ap = argparse.ArgumentParser(prog="python -m detector", description="Ellipse R-CNN: train, detect, evaluate")
    sub = ap.add_subparsers(dest="command", required=True)
    add_arguments(sub.add_parser("train", help="train (or resume) a model"))
    d = sub.add_parser("detect", help="detect ellipses in a folder of images -> detections.json")
    d.add_argument("--images", required=True, help="folder of png/jpg images")
    d.add_argument("--out", required=True, help="detections.json to write")
    e = sub.add_parser("evaluate", help="predict on a COCO+ellipse set -> COCO results with ellipse")
    e.add_argument("--set", required=True, help="annotations.json of the set")
    e.add_argument("--out", required=True, help="predictions JSON to write")
    x = sub.add_parser("export", help="copy weights, optionally as float16")
    x.add_argument("--weights", required=True, help="weights .safetensors to copy, or a training checkpoint.pt")
    x.add_argument("--out", required=True, help="weights .safetensors to write (its .json beside it)")
    x.add_argument("--fp16", action="store_true", help="store floating-point tensors as float16")
    for p in (d, e):
        p.add_argument("--weights", default=None,
                       help="weights .safetensors (its .json beside it); default: shipped fruit weights")
        p.add_argument("--device", default=None, help="cpu or cuda (default: cuda when available)")
        p.add_argument("--batch-size", type=positive_int, default=8,
                       help="images (or tiles of a large image) per forward pass (default 8; lower it to save memory)")
        p.add_argument("--score-thresh", type=float, default=None,
                       help="keep detections with at least this score (default: the model's own, 0.05)")
        size = p.add_mutually_exclusive_group()
        size.add_argument("--scale", type=positive_float, default=None,
                          help="working scale (model px per image px); default: chosen per image from probe passes")
        size.add_argument("--fruit-px", type=positive_float, default=None,
                          help="typical object diameter in the images (px); sets the working scale")
        p.add_argument("--flip-tta", action="store_true", help=flip_tta.CLI_HELP)
    return ap


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return value


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_command(PROG, lambda: _run(args))


def _run(args: argparse.Namespace) -> int:
    if args.command == "train":
        from .train import run_from_args

        return run_from_args(args)
    if args.command == "export":
        from .weights_io import export_weights

        paths = export_weights(args.weights, args.out, args.fp16)
        print(f"wrote {paths[0]} ({paths[0].stat().st_size / 1e6:.1f} MB) and {paths[1]}")
        return 0
    if args.command in ("detect", "evaluate"):
        check_output_file(args.out, "--out")
    return _detect(args) if args.command == "detect" else _evaluate(args)


if __name__ == "__main__":
    sys.exit(main())
