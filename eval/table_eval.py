"""Evaluate the trained rows of the paper's tables on a test split (``python -m eval tables evaluate``).

For each row with weights in ``RUNS/PROFILE/DATASET/ROW/model.safetensors``:

* predictions on every test image (:func:`eval.detector_eval.predict_set`), kept in the run
  folder as ``test_predictions.json`` (the COCO results form; for the qualitative figure);
* the paper's metrics with the dataset's preset (:func:`eval.metrics.compute_metrics`: AP, MR,
  AP^Theta, MR^Theta over ellipse IoU; MRbox over the IoU of the ellipses' enclosing boxes;
  AP50:95 over ellipse IoU);
* the standard COCO numbers over the *pixel* IoU of the rasterised ellipses (the paper's Table
  fddbStandard): ``AP50``, ``AP75``, ``AP50:95``;
* precision-recall and miss-rate-vs-FPPI curves at the preset's default IoU (at most
  ``CURVE_POINTS`` points each);
* the sigma calibration when the row predicts sigmas, and the training budget from its log;
* for the rows whose box head regresses whole-object boxes (``WHOLE_BOX_ROWS``: Mask R-CNN+), the
  box-IoU miss rate of those box outputs themselves (``box_output``: the paper's Mask R-CNN-bbox),
  beside the MRbox of their ellipses' enclosing boxes.

Writes ``RESULTS/PROFILE/DATASET/ROW.json``; a row whose result names the same weights (SHA-256)
is not evaluated again.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from quadric_slam.detection_metrics import (Criteria, DetectionEvaluator, ImageDetections, box_iou_matrix,
                                            ellipse_mask_similarity)
from quadric_slam.ellipse import ellipse_bbox
from quadric_slam.scene_io import atomic_write_json

from .detector_eval import load_test_set, predict_set, preset_metrics, sha256_prefix, sigma_calibration
from .metrics import BOX_IOU_RANGE, PRESETS, compute_metrics, image_detections, load_ground_truth, parse_predictions
from .table_rows import BOX_MR_COLUMNS, DATASETS, WHOLE_BOX_ROWS, row_by_key

CURVE_POINTS = 200


def _thin(xs: dict[str, np.ndarray], n: int = CURVE_POINTS) -> dict[str, list[float]]:
    """Every curve of ``xs`` (same length) at ``n`` evenly spaced indices, the last point included."""
    length = len(next(iter(xs.values()))) if xs else 0
    idx = np.unique(np.linspace(0, length - 1, min(n, length)).round().astype(int)) if length else np.zeros(0, int)
    return {k: [round(float(v), 5) for v in np.asarray(a)[idx]] for k, a in xs.items()}


def curves_at(gt, results: list[dict], iou: float) -> dict[str, list[float]]:
    """PR and MR-FPPI curves (fractions) of ``results`` at ellipse IoU ``iou``."""
    ev = DetectionEvaluator(image_detections(gt, parse_predictions(results, gt)), iou_floor=iou)
    return _thin(ev.match(Criteria.of([iou])).curves(0))


def standard_metrics(gt, results: list[dict]) -> dict:
    """COCO AP50, AP75, AP50:95 (percent) over the pixel IoU of the rasterised ellipses."""
    m = compute_metrics(gt, results, (0.50, 0.95, 0.05), (45, 45, 1), 0.5, box_iou_range=None,
                        similarity=ellipse_mask_similarity)
    return {"AP50": m["AP@0.50"], "AP75": m["AP@0.75"], "AP50:95": m["AP_star"]}


def box_output_mr(gt, results: list[dict]) -> dict:
    """MRbox (percent; ``BOX_MR_COLUMNS``) of the results' own ``bbox`` outputs ``[x, y, w, h]``
    against the GT ellipses' enclosing boxes, over box IoU 0.70:0.90 (Table bboxIoU); the
    ellipses only carry the scores and the matching order."""
    boxes: dict[int, list[list[float]]] = {}
    for r in results:  # in results order, as parse_predictions groups the ellipses
        x, y, w, h = (float(v) for v in r["bbox"])
        boxes.setdefault(r["image_id"], []).append([x, y, x + w, y + h])

    def output_box_similarity(im: ImageDetections) -> np.ndarray:
        return box_iou_matrix(np.asarray(boxes.get(im.key, []), float).reshape(-1, 4),
                              ellipse_bbox(np.asarray(im.gt_ellipses, float).reshape(-1, 5)))

    m = compute_metrics(gt, results, BOX_IOU_RANGE, (45, 45, 1), BOX_IOU_RANGE[0], box_iou_range=None,
                        similarity=output_box_similarity)
    return {c: m[c.replace("MRbox", "MR")] for c in BOX_MR_COLUMNS}  # MRbox_star, MRbox@0.70, ...


def training_summary(run: Path) -> dict:
    """Iterations, wall seconds and images/s of a training run, from its ``log.jsonl``."""
    lines = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines() if x.strip()]
    starts = [x for x in lines if x.get("type") == "start"]
    done = [x for x in lines if x.get("type") == "done"]
    train = [x for x in lines if x.get("type") == "train" and x.get("sec_per_iter")]
    out = {"iterations": done[-1]["iter"] if done else None, "batch_size": None, "device": None,
           "threads": starts[-1].get("threads") if starts else None,
           "images_per_sec": float(np.median([x["images_per_sec"] for x in train])) if train else None,
           # wall time from the first start to the end (validation and any pause included)
           "wall_seconds": float(done[-1]["time"] - starts[0]["time"]) if done and starts else None}
    if starts:
        out["device"] = starts[-1].get("device")
    cfg = run / "train_config.json"
    if cfg.is_file():
        out["batch_size"] = json.loads(cfg.read_text()).get("batch_size")
    return out


def evaluate_row(weights: Path, set_path: Path, preset: str, batch_size: int = 8,
                 box_outputs: bool = False) -> tuple[dict, list[dict]]:
    """The result document of one row's weights on a test set, and its predictions; with
    ``box_outputs`` also the MRbox of the detector's own boxes (``box_output``, :func:`box_output_mr`)."""
    from detector.inference import EllipseDetector

    _, gt, records = load_test_set(set_path)
    det = EllipseDetector.load(weights)
    t0 = time.perf_counter()
    results, predict_s = predict_set(det, records, batch_size)
    wall = time.perf_counter() - t0
    s = PRESETS[preset]
    metrics = preset_metrics(gt, results, preset)
    doc = {"weights": str(weights), "weights_sha256": sha256_prefix(weights), "set": str(set_path),
           "preset": preset, "n_images": len(records), "n_predictions": len(results),
           "ms_per_image": 1000.0 * predict_s / max(len(records), 1), "predict_wall_s": wall,
           "batch_size": batch_size, "metrics": metrics, "standard": standard_metrics(gt, results),
           "curves_iou": s["default_iou"], "curves": curves_at(gt, results, s["default_iou"])}
    if any("sigma" in r for r in results):
        doc["sigma_calibration"] = sigma_calibration(gt, results, s["default_iou"])
    if box_outputs:
        doc["box_output"] = box_output_mr(gt, results)
    return doc, results


def evaluate_rows(profile: str, dataset: str, keys: list[str], runs: Path, results: Path, data: Path,
                  batch_size: int = 8) -> list[str]:
    """Evaluate every trained row of ``keys``; returns the keys evaluated now."""
    preset = DATASETS[dataset]["preset"]
    set_path = data / "test" / "annotations.json"
    out_dir = results / profile / dataset
    done = []
    for key in keys:
        run = runs / profile / dataset / key
        weights = run / "model.safetensors"
        if not weights.is_file():
            print(f"[tables] {dataset}/{key}: not trained yet, not evaluated", flush=True)
            continue
        out = out_dir / f"{key}.json"
        old = json.loads(out.read_text()) if out.is_file() else None
        if old is not None and old.get("weights_sha256") == sha256_prefix(weights):
            preds_path = run / "test_predictions.json"
            if key in WHOLE_BOX_ROWS and "box_output" not in old and preds_path.is_file():
                # a result from before box outputs were scored: add them from the kept predictions
                old["box_output"] = box_output_mr(load_ground_truth(set_path), json.loads(preds_path.read_text()))
                atomic_write_json(out, old)
                print(f"[tables] {dataset}/{key}: evaluated; box outputs scored now", flush=True)
            else:
                print(f"[tables] {dataset}/{key}: evaluated, skipped", flush=True)
            continue
        print(f"[tables] {dataset}/{key}: evaluating on {set_path}", flush=True)
        doc, preds = evaluate_row(weights, set_path, preset, batch_size, box_outputs=key in WHOLE_BOX_ROWS)
        row = row_by_key(key)
        doc.update({"row": key, "method": row.name, "marks": row.marks, "profile": profile, "dataset": dataset,
                    "training": training_summary(run),
                    "train_config": json.loads((run / "train_config.json").read_text())})
        atomic_write_json(run / "test_predictions.json", preds)
        out_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_json(out, doc)
        done.append(key)
    return done
