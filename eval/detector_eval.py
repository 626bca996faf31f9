"""Detector evaluation helpers: a test set's records, timed prediction on it, the preset's
metrics, and sigma calibration.

* :func:`load_test_set` reads a COCO+ellipse set (optionally its first N images) as the
  validated ground truth and the detector's image records, the same images in both.
* :func:`preset_metrics` computes the paper's metrics with a preset's ranges.
* :func:`predict_set` runs an :class:`detector.inference.EllipseDetector` over a
  set's images in batches and returns the COCO results form with ``ellipse``
  and ``sigma`` (as ``python -m detector evaluate``) plus the detector's own
  time per image (image decoding excluded).
* :func:`sigma_calibration` checks the predicted 1-sigma uncertainties against
  the real errors: predictions are matched to ground truth greedily by score
  (each prediction, highest score first, takes the unmatched, non-crowd GT
  ellipse of highest ellipse IoU, if that IoU is >= ``iou``); for each matched
  pair and each parameter ``(cx, cy, a, b, theta)`` the normalised error
  ``z = |error| / sigma`` (theta error taken modulo pi, in radians). It reports
  the share with ``z <= 1`` and ``z <= 2`` and the median ``z``, beside what a
  calibrated Gaussian and Laplace error would give. Ellipse R-CNN's uncertainty
  head models each offset with a Laplace distribution (``detector.losses.
  laplace_nll_loss``) and reports its standard deviation ``sqrt(2) b`` as the
  1-sigma (``detector.ellipse_coder.offset_sigmas_to_ellipse_sigmas``), so the
  Laplace column is the reference.
"""
from __future__ import annotations

import hashlib
import math
import os
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from detector.records import prediction_to_coco
from quadric_slam.ellipse import abs_angle_difference, normalize_ellipses
from quadric_slam.iou import ellipse_iou_matrix

from .metrics import PRESETS, GroundTruthSet, compute_metrics, ground_truth_from_set

PARAMETERS = ("cx", "cy", "a", "b", "theta")

#: P(|x| <= k std) and median |x| / std of a zero-mean Gaussian and Laplace.
REFERENCE = {
    "gaussian": {"within_1sigma": math.erf(1 / math.sqrt(2)), "within_2sigma": math.erf(2 / math.sqrt(2)),
                 "median_z": 0.6744897501960817},
    "laplace": {"within_1sigma": 1 - math.exp(-math.sqrt(2)), "within_2sigma": 1 - math.exp(-2 * math.sqrt(2)),
                "median_z": math.log(2) / math.sqrt(2)},
}


def sha256_prefix(path: str | os.PathLike, n: int = 12) -> str:
    """The first ``n`` hex digits of a file's SHA-256 (to name the weights a result came from)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:n]


def command_line(argv: Sequence[str] | None = None) -> str:
    """The command this process runs, shell-quoted (interpreter relative to the working folder where it can be)."""
    exe = Path(sys.executable)
    try:
        exe = exe.relative_to(Path.cwd())
    except ValueError:
        pass
    return " ".join(shlex.quote(str(a)) for a in [exe, *(sys.argv if argv is None else argv)])


def load_test_set(set_path: str | os.PathLike, max_images: int | None = None) -> tuple[dict, GroundTruthSet, list]:
    """``(parsed COCO dict, ground truth, image records)`` of a COCO+ellipse set, limited to its first
    ``max_images`` images (all when None); the file is read and validated once
    (:func:`detector.coco_format.read_ellipse_coco_set`); raises :class:`quadric_slam.errors.InputError`
    on bad input."""
    from detector.coco_format import read_ellipse_coco_set
    from detector.dataset import records_from_set

    coco = read_ellipse_coco_set(set_path, need_images=True, require_bbox=True).subset(max_images)
    return coco.data, ground_truth_from_set(coco), records_from_set(coco)


def preset_metrics(gt: GroundTruthSet, results: list[dict], preset: str, **kwargs) -> dict:
    """:func:`eval.metrics.compute_metrics` with the ranges of ``PRESETS[preset]`` (``kwargs``: e.g.
    ``box_iou_range=None``)."""
    s = PRESETS[preset]
    return compute_metrics(gt, results, s["iou_range"], s["angle_range_deg"], s["default_iou"],
                           mr_angle_range_deg=s["mr_angle_range_deg"], **kwargs)


def predict_set(detector, records: Sequence, batch_size: int = 8, score_thresh: float | None = None,
                read_image=None, warmup: bool = True, flip: bool = False) -> tuple[list[dict], float]:
    """``(COCO results, seconds in detector.predict)`` for ``records`` (:class:`detector.dataset.ImageRecord`).
    ``flip``: horizontal-flip test-time augmentation (:mod:`detector.flip_tta`).

    ``warmup``: one untimed ``predict`` of the first batch first (allocator, kernel selection).

    Each result: ``image_id``, ``category_id`` 1, visible ``bbox`` ``[x, y, w, h]``,
    ``score``, ``ellipse`` (px, rad) and, when the model predicts it, ``sigma`` (1-sigma).
    """
    if read_image is None:
        from detector.image_io import read_image_rgb as read_image
    results: list[dict] = []
    seconds = 0.0
    if warmup and len(records):
        detector.predict([read_image(r.path) for r in records[:batch_size]], batch_size=batch_size,
                         score_thresh=score_thresh, flip=flip)
    for start in range(0, len(records), max(1, int(batch_size))):
        chunk = records[start:start + batch_size]
        images = [read_image(r.path) for r in chunk]
        t0 = time.perf_counter()
        preds = detector.predict(images, batch_size=batch_size, score_thresh=score_thresh, flip=flip)
        seconds += time.perf_counter() - t0
        for rec, pred in zip(chunk, preds):
            results.extend(prediction_to_coco(pred, rec.image_id))
    return results, seconds


def greedy_match(gt: np.ndarray, pred: np.ndarray, scores: np.ndarray, iou: float,
                 gt_ignore: np.ndarray | None = None) -> list[tuple[int, int]]:
    """``(pred index, gt index)`` pairs: by decreasing score, each prediction takes the free GT of highest
    IoU >= ``iou``."""
    if len(gt) == 0 or len(pred) == 0:
        return []
    m = ellipse_iou_matrix(pred, gt)
    if gt_ignore is not None:
        m[:, np.asarray(gt_ignore, bool)] = -1.0
    taken = np.zeros(len(gt), bool)
    pairs = []
    for p in np.argsort(-np.asarray(scores, float), kind="stable"):
        row = np.where(taken, -1.0, m[p])
        g = int(np.argmax(row))
        if row[g] >= iou:
            taken[g] = True
            pairs.append((int(p), g))
    return pairs


def _summary(z: np.ndarray) -> dict:
    z = z[np.isfinite(z)]
    if z.size == 0:
        return {"n": 0, "within_1sigma": None, "within_2sigma": None, "median_z": None}
    return {"n": int(z.size), "within_1sigma": float(np.mean(z <= 1.0)), "within_2sigma": float(np.mean(z <= 2.0)),
            "median_z": float(np.median(z))}


def sigma_calibration(gt: GroundTruthSet, results: Sequence[dict], iou: float = 0.7) -> dict:
    """Calibration of the predicted ``sigma`` against matched GT (see the module docstring).

    ``results``: COCO results with ``image_id``, ``ellipse``, ``score`` and ``sigma``
    (those without ``sigma`` are matched but not scored). Returns ``{"iou", "n_matched",
    "n_with_sigma", "per_parameter": {name: {n, within_1sigma, within_2sigma, median_z,
    median_abs_error}}, "reference": REFERENCE}`` with shares as fractions in [0, 1];
    ``median_abs_error`` in px (rad for theta).
    """
    by_image: dict = {}
    for r in results:
        by_image.setdefault(r["image_id"], []).append(r)
    errors, sigmas = [], []
    n_matched = 0
    for iid in gt.image_ids:
        preds = by_image.get(iid, [])
        g = gt.ellipses[iid]
        if not preds or len(g) == 0:
            continue
        pe = normalize_ellipses(np.array([p["ellipse"] for p in preds], float).reshape(-1, 5))
        pairs = greedy_match(g, pe, np.array([p["score"] for p in preds], float), iou, gt.ignore.get(iid))
        n_matched += len(pairs)
        for pi, gi in pairs:
            sig = preds[pi].get("sigma")
            if sig is None:
                continue
            e = pe[pi] - g[gi]
            e[4] = abs_angle_difference(pe[pi][4], g[gi][4])
            errors.append(np.abs(e))
            sigmas.append(np.asarray(sig, float))
    err = np.array(errors, float).reshape(-1, 5)
    sig = np.array(sigmas, float).reshape(-1, 5)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = err / sig
    per = {}
    for k, name in enumerate(PARAMETERS):
        s = _summary(z[:, k])
        s["median_abs_error"] = float(np.median(err[:, k])) if len(err) else None
        s["median_sigma"] = float(np.median(sig[:, k])) if len(sig) else None
        per[name] = s
    return {"iou": iou, "n_matched": n_matched, "n_with_sigma": len(err), "per_parameter": per,
            "reference": REFERENCE}
