"""``python -m eval metrics``: evaluate a predictions file against a COCO+ellipse set.

```
python -m eval metrics --gt SET.json --pred PRED.json [--preset soe|sof]
       [--iou 0.75:0.95[:0.05]] [--angles 10:2[:2]] [--mr-angles 5:1[:1]]
       [--default-iou 0.75] [--out M.json] [--md M.md]
```
Prints the metrics JSON object (percent; ``null`` where undefined), writes it
to ``--out`` and a Markdown table to ``--md`` (default: ``--out`` with ``.md``),
both atomically. Ranges are ``start:stop[:step]`` with both ends included;
without ``--preset`` the defaults are those of ``eval.metrics.compute_metrics``
(IoU 0.75:0.95 step 0.05, angles 10:2 step 2 for AP^Theta and MR^Theta,
default IoU = first IoU); a preset supplies the paper's values for any of
these not given. Exit status 0 done, 2 bad input (one line on stderr).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from quadric_slam.errors import InputError, check_output_file, run_command
from quadric_slam.scene_io import atomic_write_json, atomic_write_text

from .metrics import PRESETS, compute_metrics, load_ground_truth, load_predictions, metrics_markdown

PROG = "python -m eval metrics"
DEFAULTS = {"iou_range": (0.75, 0.95, 0.05), "angle_range_deg": (10, 2, 2),
            "mr_angle_range_deg": None, "default_iou": None}


def parse_range(text: str, default_step: float, option: str, bounds: tuple[float, float] = (0.0, 1.0)
                ) -> tuple[float, float, float]:
    """``"0.75:0.95"`` or ``"0.75:0.95:0.05"`` -> ``(start, stop, step)``; a single value -> one threshold.
    Every threshold must lie in ``(bounds[0], bounds[1]]`` (IoU in (0, 1], angles in (0, 180] degrees)."""
    parts = text.split(":")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise InputError("command line", option, None, f"{text!r} is not start:stop[:step]") from None
    if len(values) == 1:
        return (values[0], values[0], 0.0)
    if len(values) not in (2, 3) or not all(map(lambda v: v == v and abs(v) != float("inf"), values)):
        raise InputError("command line", option, None, f"{text!r} is not start:stop[:step]")
    lo, hi = bounds
    for v in values[:2]:
        if not lo < v <= hi:
            raise InputError("command line", option, None,
                             f"{text!r}: thresholds must be in ({lo:g}, {hi:g}], got {v:g}")
    step = values[2] if len(values) == 3 else default_step
    if step == 0 and values[0] != values[1]:
        raise InputError("command line", option, None, "step must be non-zero")
    from quadric_slam.detection_metrics import threshold_range
    try:
        threshold_range(values[0], values[1], step)
    except ValueError as e:
        raise InputError("command line", option, None, str(e)) from None
    return (values[0], values[1], step)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n")[0])
    p.add_argument("--gt", required=True, help="COCO+ellipse set (SET.json)")
    p.add_argument("--pred", required=True, help="predictions: COCO results with 'ellipse', or detections.json")
    p.add_argument("--preset", choices=sorted(PRESETS), help="the paper's ranges for SOE or SOF/ROF")
    p.add_argument("--iou", help="ellipse IoU range for AP/MR, start:stop[:step] (step 0.05)")
    p.add_argument("--angles", help="angle range (deg) for AP^Theta, start:stop[:step]")
    p.add_argument("--mr-angles", help="angle range (deg) for MR^Theta (default: --angles)")
    p.add_argument("--default-iou", type=float, help="IoU for AP^Theta/MR^Theta (default: first IoU)")
    p.add_argument("--max-dets", type=int, default=100, help="predictions kept per image (default 100)")
    p.add_argument("--out", help="write the JSON object here")
    p.add_argument("--md", help="write the Markdown table here (default: --out with .md)")
    return p


def main(argv: list[str] | None = None) -> int:
    return run_command(PROG, lambda: _main(argv))


def _main(argv: list[str] | None) -> int:
    args = build_parser().parse_args(argv)
    settings = dict(PRESETS[args.preset]) if args.preset else dict(DEFAULTS)
    angle_step = settings["angle_range_deg"][2]
    if args.iou:
        settings["iou_range"] = parse_range(args.iou, 0.05, "--iou")
    if args.angles:
        settings["angle_range_deg"] = parse_range(args.angles, angle_step, "--angles", (0.0, 180.0))
    if args.mr_angles:
        settings["mr_angle_range_deg"] = parse_range(args.mr_angles, angle_step, "--mr-angles", (0.0, 180.0))
    elif args.angles:
        settings["mr_angle_range_deg"] = None
    if args.default_iou is not None:
        if not 0 < args.default_iou <= 1:
            raise InputError("command line", "--default-iou", None, "must be in (0, 1]")
        settings["default_iou"] = args.default_iou
    elif args.iou:
        settings["default_iou"] = None
    if args.max_dets < 1:
        raise InputError("command line", "--max-dets", None, "must be >= 1")
    md_path = args.md or (str(Path(args.out).with_suffix(".md")) if args.out else None)
    for option, path in (("--out", args.out), ("--md", md_path)):
        if path:
            check_output_file(path, option)
    gt = load_ground_truth(args.gt)
    preds = load_predictions(args.pred, gt)
    start = time.perf_counter()
    metrics = compute_metrics(gt, preds, settings["iou_range"], settings["angle_range_deg"],
                              settings["default_iou"], mr_angle_range_deg=settings["mr_angle_range_deg"],
                              max_dets=args.max_dets)
    elapsed = time.perf_counter() - start
    print(json.dumps(metrics, indent=2))
    print(f"evaluated {len(gt.image_ids)} images in {elapsed:.2f} s", file=sys.stderr)
    try:
        if args.out:
            atomic_write_json(args.out, metrics)
        if md_path:
            atomic_write_text(md_path, metrics_markdown(metrics, method=Path(args.pred).stem))
    except OSError as e:
        print(f"error: cannot write {e.filename or md_path}: {e.strerror}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
