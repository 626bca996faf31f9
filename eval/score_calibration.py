"""Score calibration of a native-scale detector on validation photos: ``python -m eval calibrate-scores``.

``python -m eval calibrate-scores --weights W --results DIR [DIR ...] [--write]``

Each ``DIR`` is the output of ``python -m eval real-photos --weights W --set SPLIT`` on a
*validation* split (its ``metrics.json`` names the split, ``predictions.json`` holds every
detection). The command finds the score threshold ``t*`` that maximises the mean F1 over the splits
(box IoU 0.5, the matching of :mod:`eval.real_photos`) and the logit shift that moves ``t*`` to
0.5: the model's score is ``sigmoid(z - score_logit_shift)`` (``ModelConfig.score_logit_shift``),
so the new shift is the old one plus ``logit(t*)``. The ordering of the detections, and so every AP
and miss rate, is unchanged; only what "score 0.5" means moves, so that a user's default threshold
is a good operating point. ``--write`` stores the shift (and the curve it came from, under
``metadata.score_calibration``) in the weights' JSON config; the tensors are not touched.

Fit it on validation splits only: the numbers it prints on those splits are then optimistic by
the choice of one number, which the README says next to them.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from quadric_slam.errors import InputError, run_command
from quadric_slam.scene_io import atomic_write_json

THRESHOLDS = np.round(np.arange(0.05, 0.99, 0.01), 2)


def logit(p: float) -> float:
    return math.log(p / (1.0 - p))


def f1_curve(set_path: str | Path, results: list[dict], thresholds=THRESHOLDS, iou: float = 0.5) -> np.ndarray:
    """F1 (fraction) of ``results`` on the split at every threshold."""
    from detector.dataset import read_ellipse_coco

    from .real_photos import split_images, split_kind, threshold_metrics

    records = read_ellipse_coco(set_path, require_ellipse=False)
    ids = {r["image_id"] for r in results}
    records = [r for r in records if r.image_id in ids] or records
    kind = split_kind(records)
    images = split_images(records, results)
    return np.array([threshold_metrics(images, kind, float(t), iou)["f1"] for t in thresholds], float)


def best_threshold(curves: list[np.ndarray], thresholds=THRESHOLDS) -> tuple[float, np.ndarray]:
    """``(t*, mean F1 curve)``: the threshold with the highest mean F1 over the splits."""
    mean = np.mean(np.stack(curves), axis=0)
    return float(thresholds[int(np.argmax(mean))]), mean


def _read_result_dir(d: Path) -> tuple[str, list[dict]]:
    try:
        metrics = json.loads((d / "metrics.json").read_text(encoding="utf-8"))
        preds = json.loads((d / "predictions.json").read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise InputError(str(d), None, None,
                         f"not a real-photos output folder ({Path(exc.filename).name} missing)") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(str(d), None, None, f"unreadable real-photos output ({exc})") from None
    if not isinstance(metrics, dict) or not isinstance(metrics.get("set"), str) or not isinstance(preds, list):
        raise InputError(str(d / "metrics.json"), None, "set",
                         "expected the metrics.json of python -m eval real-photos")
    return metrics["set"], preds


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m eval calibrate-scores", description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", required=True,
                    help="the weights the results were made with (.safetensors, .json beside it)")
    ap.add_argument("--results", nargs="+", required=True, help="real-photos output folders of validation splits")
    ap.add_argument("--write", action="store_true", help="store the new score_logit_shift in the weights' JSON")
    args = ap.parse_args(argv)

    def body() -> int:
        from detector.weights_io import config_path_for, read_weights_config

        config, meta = read_weights_config(args.weights)
        curves, names = [], []
        for d in args.results:
            set_path, preds = _read_result_dir(Path(d))
            curves.append(f1_curve(set_path, preds))
            names.append(set_path)
        t, mean = best_threshold(curves)
        shift = float(config.score_logit_shift) + logit(t)
        i05 = int(np.argmin(np.abs(THRESHOLDS - 0.5)))
        i = int(np.argmax(mean))
        for name, c in zip(names, curves):
            print(f"{name}: F1 {100 * c[i05]:.1f} at 0.5 -> {100 * c[i]:.1f} at {t:.2f}")
        print(f"mean F1 {100 * mean[i05]:.1f} -> {100 * mean[i]:.1f}; "
              f"score_logit_shift {config.score_logit_shift:.3f} -> {shift:.3f}")
        if args.write:
            path = config_path_for(args.weights)
            doc = json.loads(path.read_text(encoding="utf-8"))
            doc["model"]["score_logit_shift"] = shift
            doc.setdefault("metadata", {})["score_calibration"] = {
                "fitted_on": names, "threshold_before": t, "mean_f1_at_0.5_before": float(mean[i05]),
                "mean_f1_at_best": float(mean[i]), "logit_shift": shift,
                "command": "python -m eval calibrate-scores " + " ".join(argv if argv is not None else sys.argv[2:])}
            atomic_write_json(path, doc)
            print(f"wrote {path}")
        return 0

    return run_command("python -m eval calibrate-scores", body)


if __name__ == "__main__":
    sys.exit(main())
