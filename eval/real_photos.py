"""``python -m eval real-photos``: run a detector on a split of real annotated photos and score it.

```
python -m eval real-photos --weights W.safetensors --set SPLIT/annotations.json --out DIR
       [--score-thresh 0.5] [--iou 0.5] [--scale S | --fruit-px P] [--figure N]
       [--batch-size 8] [--device cpu|cuda] [--max-images N]
```

The splits are those of ``../shared/data/real/`` (its README): ACFR apples (one *circle* per
apple, written as the ellipse ``[cx, cy, r, r, 0]``; ``bbox`` the circle's box clipped to the
image) and Pear640 (visible boxes only, no ellipse). Every image is run at its native size; the
native-scale model picks its working scale itself unless ``--scale`` (input px -> model px) or
``--fruit-px`` (the fruit's typical diameter in input px) is given.

Writes into ``DIR``:

* ``predictions.json``: the COCO results form, one entry per prediction at the model's own
  score threshold: ``image_id``, ``category_id`` 1, ``ellipse`` ``[cx, cy, a, b, theta]``
  (px, rad), ``bbox`` = the predicted *visible* box ``[x, y, w, h]`` (pixel-edge extents,
  ``x = u_min - 0.5``), ``score`` and ``sigma`` (1-sigma of the ellipse parameters, where the
  model predicts it).
* ``metrics.json`` and ``metrics.md``. Which metrics depends on the split's annotations
  (:func:`split_kind`):

  - **at the score threshold** (both kinds): precision, recall and F1 of the predictions with
    ``score >= --score-thresh``, matched to the GT greedily by score (the engine's COCO rule,
    :func:`match_boxes`) at box IoU ``>= --iou``. The boxes compared: for an ellipse/circle
    split, the axis-aligned box of the predicted *ellipse* (Eq. 4) clipped to the image extent
    ``[-0.5, W-0.5] x [-0.5, H-0.5]`` against the GT ``bbox`` (the GT circle's box, clipped the
    same way); for a box-only split, the predicted *visible* box against the GT visible box.
    GT boxes narrower than :data:`SLIVER_PX` px on a side (slivers cut at crop edges) are
    ignored: a prediction matching one is neither a TP nor an FP. For ellipse splits also the
    median centre error of the matches, in px and as a fraction of the GT radius
    (``sqrt(a b)``).
  - **box AP** (both kinds): COCO AP of the same boxes at IoU 0.50, 0.75 and 0.50:0.95 with all
    scores (:mod:`quadric_slam.detection_metrics`, the one engine, slivers as ignore regions).
  - **the paper's ellipse metrics** (ellipse/circle splits): AP_star, AP@0.70..0.90, MR_star,
    MR@..., AP50:95 and MRbox over ellipse IoU with the SOF/ROF preset
    (:func:`eval.detector_eval.preset_metrics`), all scores. On a circle split AP^Theta and
    MR^Theta are reported as ``"undefined (circles)"``: a circle has no orientation.
  - **timing**: mean seconds per image in ``detector.predict`` (decoding excluded, one untimed
    warm-up image first) and the mean working scale it chose.

* ``detections.png`` with ``--figure N``: ``N`` images of the split (deterministic: evenly over
  those with at least the median number of fruit, and at least 3) with the GT (green) and the
  predictions at ``score >= --score-thresh`` (ellipses red, visible boxes thin orange); images
  under 400 px are drawn 2x.

Exit status 0 done, 2 bad input (one line on stderr).
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from detector.flip_tta import CLI_HELP as FLIP_TTA_HELP
from detector.records import prediction_to_coco
from quadric_slam.detection_metrics import (COCO_IOU_THRESHOLDS, Criteria, DetectionEvaluator, ImageDetections,
                                            box_iou_matrix)
from quadric_slam.ellipse import ellipse_bbox
from quadric_slam.errors import InputError, run_command
from quadric_slam.scene_io import atomic_write_json, atomic_write_text

#: GT boxes with a side under this many px are ignore regions (Pear640's slivers at crop edges).
SLIVER_PX = 4.0
#: The metric preset of the paper's ROF table (ellipse IoU 0.70:0.90, AP^Theta 45:5 step 10 at 0.7).
ROF_PRESET = "sof"
UNDEFINED_CIRCLES = "undefined (circles)"

GT_COLOR = (40, 220, 40)        # RGB green
GT_IGNORED_COLOR = (150, 150, 150)
PRED_COLOR = (255, 40, 40)      # RGB red: predicted ellipses
PRED_BOX_COLOR = (255, 165, 0)  # RGB orange: predicted visible boxes


# --------------------------------------------------------------------------- matching and counts


def sliver_mask(boxes: np.ndarray, min_side: float = SLIVER_PX) -> np.ndarray:
    """``(N,)`` bool: boxes ``[x0, y0, x1, y1]`` (px) narrower than ``min_side`` on either side."""
    b = np.asarray(boxes, float).reshape(-1, 4)
    return ((b[:, 2] - b[:, 0]) < min_side) | ((b[:, 3] - b[:, 1]) < min_side)


def clipped_ellipse_boxes(ellipses: np.ndarray, width: int, height: int) -> np.ndarray:
    """Axis-aligned boxes ``[x0, y0, x1, y1]`` of ellipses (Eq. 4) clipped to the image extent
    ``[-0.5, width-0.5] x [-0.5, height-0.5]`` (px, pixel centres at integers)."""
    from detector.augment import clip_boxes

    e = np.asarray(ellipses, float).reshape(-1, 5)
    return clip_boxes(ellipse_bbox(e), width, height) if len(e) else np.zeros((0, 4))


def match_boxes(gt_boxes: np.ndarray, pred_boxes: np.ndarray, scores: np.ndarray, iou: float = 0.5,
                gt_ignore: np.ndarray | None = None) -> tuple[list[tuple[int, int]], np.ndarray]:
    """Greedy matching by score at box IoU ``>= iou``: ``(pairs, ignored)``.

    The rule of :func:`quadric_slam.detection_metrics.match_sorted_detections` (COCO's): by
    decreasing score (stable), each prediction takes the unmatched ordinary GT of highest IoU
    (ties: the later GT); only when none qualifies, an ignore-region GT (which may be taken many
    times). ``pairs``: ``(pred index, gt index)`` of the matches to ordinary GT (indices into the
    inputs); ``ignored`` ``(D,)`` bool: predictions matched to an ignore region (neither TP nor
    FP). Every other prediction is a false positive.
    """
    gt = np.asarray(gt_boxes, float).reshape(-1, 4)
    pred = np.asarray(pred_boxes, float).reshape(-1, 4)
    ig = np.zeros(len(gt), bool) if gt_ignore is None else np.asarray(gt_ignore, bool).reshape(-1)
    ignored = np.zeros(len(pred), bool)
    pairs: list[tuple[int, int]] = []
    if len(gt) == 0 or len(pred) == 0:
        return pairs, ignored
    sim = box_iou_matrix(pred, gt)
    thr = min(float(iou), 1 - 1e-10)
    taken = np.zeros(len(gt), bool)
    for p in np.argsort(-np.asarray(scores, float).reshape(-1), kind="mergesort"):
        ok = sim[p] >= thr
        for pool in (~ig & ~taken, ig):
            c = ok & pool
            if c.any():
                row = np.where(c, sim[p], -np.inf)
                g = len(gt) - 1 - int(np.argmax(row[::-1]))  # last of the maxima
                if ig[g]:
                    ignored[p] = True
                else:
                    taken[g] = True
                    pairs.append((int(p), g))
                break
    return pairs, ignored


@dataclass
class SplitImage:
    """One evaluated image: GT and predictions (px; boxes ``[x0, y0, x1, y1]``, ellipses
    ``[cx, cy, a, b, theta]``, NaN rows for box-only GT)."""

    image_id: int
    width: int
    height: int
    gt_boxes: np.ndarray        # (G, 4) the GT bbox (visible part / clipped circle box)
    gt_ellipses: np.ndarray     # (G, 5)
    pred_ellipses: np.ndarray   # (D, 5)
    pred_boxes: np.ndarray      # (D, 4) the predicted visible boxes
    pred_scores: np.ndarray     # (D,)

    def match_boxes_pred(self, kind: str) -> np.ndarray:
        """The predicted boxes compared with ``gt_boxes``: the clipped ellipse boxes for an ellipse
        or circle split, the visible boxes for a box-only split."""
        if kind == "boxes":
            return self.pred_boxes
        return clipped_ellipse_boxes(self.pred_ellipses, self.width, self.height)

    @property
    def gt_ignore(self) -> np.ndarray:
        return sliver_mask(self.gt_boxes)


def _ratio(num: float, den: float) -> float | None:
    return None if den <= 0 else float(num / den)


def threshold_metrics(images: Sequence[SplitImage], kind: str, score_thresh: float = 0.5,
                      iou: float = 0.5) -> dict:
    """Precision / recall / F1 (fractions in [0, 1]; ``None`` where undefined) at ``score >=
    score_thresh`` and box IoU ``>= iou`` (see the module docstring), with the counts and, for
    ellipse splits, the median centre error of the matches (px and fraction of the GT radius)."""
    tp = fp = fn = n_ignored_pred = n_ignored_gt = 0
    err_px: list[float] = []
    err_frac: list[float] = []
    for im in images:
        keep = np.asarray(im.pred_scores, float) >= score_thresh
        ig = im.gt_ignore
        n_ignored_gt += int(ig.sum())
        boxes = im.match_boxes_pred(kind)[keep]
        pairs, ignored = match_boxes(im.gt_boxes, boxes, im.pred_scores[keep], iou, ig)
        tp += len(pairs)
        n_ignored_pred += int(ignored.sum())
        fp += int(keep.sum()) - len(pairs) - int(ignored.sum())
        fn += int((~ig).sum()) - len(pairs)
        if kind != "boxes":
            pe = im.pred_ellipses[keep]
            for p, g in pairs:
                d = float(np.hypot(*(pe[p, :2] - im.gt_ellipses[g, :2])))
                err_px.append(d)
                err_frac.append(d / float(np.sqrt(im.gt_ellipses[g, 2] * im.gt_ellipses[g, 3])))
    precision, recall = _ratio(tp, tp + fp), _ratio(tp, tp + fn)
    f1 = _ratio(2 * tp, 2 * tp + fp + fn)  # = 2PR / (P + R); 0 (not undefined) when nothing is found
    out = {"score_thresh": float(score_thresh), "iou": float(iou),
           "boxes": ("visible boxes" if kind == "boxes"
                     else "predicted ellipse's box vs GT bbox, both clipped to the image"),
           "tp": tp, "fp": fp, "fn": fn, "ignored_predictions": n_ignored_pred, "ignored_gt": n_ignored_gt,
           "precision": precision, "recall": recall, "f1": f1}
    if kind != "boxes":
        out["median_center_error_px"] = float(np.median(err_px)) if err_px else None
        out["median_center_error_frac_radius"] = float(np.median(err_frac)) if err_frac else None
    return out


def box_ap(images: Sequence[SplitImage], kind: str, max_dets: int = 100) -> dict:
    """COCO box AP (percent; ``None`` without GT) at IoU 0.50, 0.75 and 0.50:0.95, all scores, by
    the engine (:class:`quadric_slam.detection_metrics.DetectionEvaluator`) with box IoU as the
    similarity and slivers as ignore regions."""
    boxes = {im.image_id: (im.match_boxes_pred(kind), im.gt_boxes) for im in images}

    def similarity(d: ImageDetections) -> np.ndarray:
        pb, gb = boxes[d.key]
        return box_iou_matrix(pb, gb)

    # the engine counts GT and predictions from these arrays; the similarity above decides the matches
    dets = [ImageDetections(gt_ellipses=np.zeros((len(im.gt_boxes), 5)),
                            pred_ellipses=np.zeros((len(im.pred_scores), 5)),
                            pred_scores=np.asarray(im.pred_scores, float), gt_ignore=im.gt_ignore,
                            width=im.width, height=im.height, key=im.image_id) for im in images]
    ev = DetectionEvaluator(dets, max_dets, {"box_iou": similarity})

    def pct(x: float) -> float | None:
        return None if not math.isfinite(x) else float(100 * x)

    ap = ev.match(Criteria.of([0.5, 0.75]), "box_iou").ap()
    coco = ev.match(Criteria.of(COCO_IOU_THRESHOLDS), "box_iou").ap()
    return {"AP50": pct(ap[0]), "AP75": pct(ap[1]),
            "AP50:95": pct(float(np.mean(coco))) if np.all(np.isfinite(coco)) else None}


def split_kind(records: Sequence) -> str:
    """``"circles"`` (every GT has an ellipse, none an orientation: ACFR), ``"ellipses"`` (every GT
    has an ellipse, some an orientation) or ``"boxes"`` (no GT has an ellipse: Pear640). A split
    mixing box-only and ellipse annotations raises :class:`InputError`."""
    known = np.concatenate([r.ellipse_known for r in records]) if records else np.zeros(0, bool)
    angle = np.concatenate([r.angle_known for r in records]) if records else np.zeros(0, bool)
    if known.size and not known.any():
        return "boxes"
    if not known.all():
        raise InputError(str(records[0].path.parent), None, "annotations",
                         "mixes box-only and ellipse annotations (expected one kind per split)")
    return "ellipses" if angle.any() else "circles"


def ellipse_metrics(set_path: str | Path, results: list[dict], kind: str) -> dict:
    """The paper's metrics (percent) over ellipse IoU with the ROF preset, via the one engine; on a
    circle split AP^Theta / MR^Theta are :data:`UNDEFINED_CIRCLES` (a circle has no orientation)."""
    from .detector_eval import preset_metrics
    from .metrics import load_ground_truth

    m = preset_metrics(load_ground_truth(set_path), results, ROF_PRESET)
    if kind == "circles":
        m = {k: v for k, v in m.items() if not k.startswith(("APtheta@", "MRtheta@"))}
        m["AP_theta_star"] = UNDEFINED_CIRCLES
        m["MR_theta_star"] = UNDEFINED_CIRCLES
    return m


# --------------------------------------------------------------------------- running the detector


def run_detector(detector, records: Sequence, batch_size: int = 8, scale: float | None = None,
                 fruit_px: float | None = None, read_image: Callable | None = None,
                 flip: bool = False) -> tuple[list[dict], dict]:
    """``(COCO results, timing)`` of ``detector`` (an :class:`detector.inference.EllipseDetector`)
    over ``records`` at native size. ``timing``: ``seconds_per_image`` (mean time in ``predict``,
    decoding excluded, after one untimed warm-up image), ``mean_scale`` / ``min_scale`` /
    ``max_scale`` (the working scale chosen per image: model px per input px)."""
    if read_image is None:
        from detector.image_io import read_image_rgb as read_image
    results: list[dict] = []
    scales: list[float] = []
    seconds = 0.0
    if records:
        detector.predict([read_image(records[0].path)], batch_size=1, scale=scale, fruit_px=fruit_px, flip=flip)
    step = max(1, int(batch_size))
    for start in range(0, len(records), step):
        chunk = records[start:start + step]
        images = [read_image(r.path) for r in chunk]
        t0 = time.perf_counter()
        preds = detector.predict(images, batch_size=step, scale=scale, fruit_px=fruit_px, flip=flip)
        seconds += time.perf_counter() - t0
        for rec, pred in zip(chunk, preds):
            results += prediction_to_coco(pred, rec.image_id)
            if pred.get("scale") is not None:
                scales.append(float(pred["scale"]))
    n = len(records)
    timing = {"seconds_per_image": seconds / n if n else None, "images": n,
              "mean_scale": float(np.mean(scales)) if scales else None,
              "min_scale": float(np.min(scales)) if scales else None,
              "max_scale": float(np.max(scales)) if scales else None}
    return results, timing


def split_images(records: Sequence, results: Sequence[dict]) -> list[SplitImage]:
    """Per-image GT and predictions (results grouped by ``image_id``, in results order)."""
    by_image: dict = {}
    for r in results:
        by_image.setdefault(r["image_id"], []).append(r)
    out = []
    for rec in records:
        rs = by_image.get(rec.image_id, [])
        boxes = np.array([[r["bbox"][0], r["bbox"][1], r["bbox"][0] + r["bbox"][2], r["bbox"][1] + r["bbox"][3]]
                          for r in rs], float).reshape(-1, 4)
        out.append(SplitImage(rec.image_id, rec.width, rec.height, np.asarray(rec.boxes, float).reshape(-1, 4),
                              np.asarray(rec.ellipses, float).reshape(-1, 5),
                              np.array([r["ellipse"] for r in rs], float).reshape(-1, 5), boxes,
                              np.array([r["score"] for r in rs], float)))
    return out


def weights_budget(metadata: dict | None) -> dict | None:
    """The training budget in a weights file's metadata: ``iterations``, ``batch_size``,
    ``crop_size`` (px, 0/None = whole images), ``train_set`` (None where absent)."""
    if not metadata:
        return None
    tc = metadata.get("train_config") or {}
    return {"iterations": metadata.get("iterations"), "batch_size": tc.get("batch_size"),
            "crop_size": tc.get("crop_size"), "train_set": metadata.get("train_set")}


def evaluate(set_path: str | Path, records: Sequence, results: list[dict], score_thresh: float = 0.5,
             iou: float = 0.5) -> dict:
    """Every metric of the module docstring for ``results`` on the split ``records`` (read from
    ``set_path`` with :func:`detector.dataset.read_ellipse_coco`)."""
    kind = split_kind(records)
    images = split_images(records, results)
    out = {"set": str(set_path), "split_kind": kind, "n_images": len(records),
           "n_gt": int(sum(len(im.gt_boxes) for im in images)), "n_predictions": len(results),
           "at_threshold": threshold_metrics(images, kind, score_thresh, iou),
           "box_ap": box_ap(images, kind)}
    if kind == "boxes":
        out["ellipse_metrics"] = None
        out["orientation"] = "undefined (box-only annotations: no GT ellipse)"
    else:
        out["ellipse_metrics"] = ellipse_metrics(set_path, results, kind)
        if kind == "circles":
            out["orientation"] = (f"{UNDEFINED_CIRCLES}: every GT is a circle (a = b), which has no axis "
                                  "angle, so AP^Theta / MR^Theta cannot be scored")
    return out


# --------------------------------------------------------------------------- the figure


def pick_figure_records(records: Sequence, n: int) -> list:
    """``n`` records, deterministic: evenly spaced (in file order) over the images with at least
    ``max(3, median)`` GT objects, or the ``n`` images with the most GT where fewer qualify."""
    if n <= 0 or not records:
        return []
    counts = np.array([len(r.boxes) for r in records])
    cand = [r for r, c in zip(records, counts) if c >= max(3.0, float(np.median(counts)))]
    if len(cand) < n:
        order = np.argsort(-counts, kind="stable")[:n]
        cand = [records[i] for i in sorted(order)]
    idx = np.unique(np.round(np.linspace(0, len(cand) - 1, min(n, len(cand)))).astype(int))
    return [cand[i] for i in idx]


def _draw_box(canvas: np.ndarray, box, scale: int, color, thickness: int = 1) -> None:
    """A box ``[x0, y0, x1, y1]`` (pixel-edge extents of the source image) on a ``scale``x canvas."""
    from .contact_sheet import SHIFT

    f = 1 << SHIFT
    x0, y0, x1, y1 = (float(v) for v in box)
    p0 = (int(round((x0 + 0.5) * scale * f)), int(round((y0 + 0.5) * scale * f)))
    p1 = (int(round(((x1 + 0.5) * scale - 1) * f)), int(round(((y1 + 0.5) * scale - 1) * f)))
    cv2.rectangle(canvas, p0, p1, color, thickness, cv2.LINE_AA, SHIFT)


def draw_detections(rgb: np.ndarray, image: SplitImage, kind: str, score_thresh: float, title: str) -> np.ndarray:
    """One tile: the image (2x when its longer side is under 400 px) with the GT in green (ellipse
    or, for box-only GT, box; ignored slivers grey), the predicted ellipses (red) and visible boxes
    (thin orange) at ``score >= score_thresh``, and a title strip."""
    from .contact_sheet import draw_ellipse

    scale = 2 if max(rgb.shape[:2]) < 400 else 1
    canvas = cv2.resize(rgb, None, fx=scale, fy=scale, interpolation=cv2.INTER_LINEAR) if scale > 1 else rgb.copy()
    ig = image.gt_ignore
    for g in range(len(image.gt_boxes)):
        if kind == "boxes":
            _draw_box(canvas, image.gt_boxes[g], scale, GT_IGNORED_COLOR if ig[g] else GT_COLOR, 2)
        else:
            draw_ellipse(canvas, image.gt_ellipses[g], scale, GT_COLOR, 2)
    keep = np.nonzero(image.pred_scores >= score_thresh)[0]
    for k in keep:
        _draw_box(canvas, image.pred_boxes[k], scale, PRED_BOX_COLOR, 1)
    for k in keep:
        draw_ellipse(canvas, image.pred_ellipses[k], scale, PRED_COLOR, 2)
    strip = np.full((26, canvas.shape[1], 3), 255, np.uint8)
    cv2.putText(strip, title, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([strip, canvas], axis=0)


def detections_figure(records: Sequence, results: Sequence[dict], n: int, score_thresh: float,
                      read_image: Callable | None = None) -> np.ndarray:
    """The ``--figure`` grid (RGB uint8): :func:`pick_figure_records` images, 3 per row, under a
    legend line."""
    from .contact_sheet import tile_grid

    if read_image is None:
        from detector.image_io import read_image_rgb as read_image
    kind = split_kind(records)
    picked = pick_figure_records(records, n)
    images = {im.image_id: im for im in split_images(picked, results)}
    tiles = []
    for rec in picked:
        im = images[rec.image_id]
        n_pred = int((im.pred_scores >= score_thresh).sum())
        title = f"{Path(rec.file_name).stem[:34]}  GT {len(im.gt_boxes)}  pred {n_pred}"
        tiles.append(draw_detections(read_image(rec.path), im, kind, score_thresh, title))
    if not tiles:
        raise InputError("--figure", None, None, "the split has no images to draw")
    th, tw = max(t.shape[0] for t in tiles), max(t.shape[1] for t in tiles)
    tiles = [np.pad(t, ((0, th - t.shape[0]), (0, tw - t.shape[1]), (0, 0)), constant_values=255) for t in tiles]
    sheet = tile_grid(tiles, min(3, len(tiles)))
    legend = np.full((30, sheet.shape[1], 3), 255, np.uint8)
    x = 8
    for text, color in (("ground truth", GT_COLOR), (f"predicted ellipse (score >= {score_thresh:g})", PRED_COLOR),
                        ("predicted visible box", PRED_BOX_COLOR)):
        cv2.line(legend, (x, 15), (x + 24, 15), color, 3, cv2.LINE_AA)
        cv2.putText(legend, text, (x + 30, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        x += 40 + cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)[0][0]
    return np.concatenate([legend, sheet], axis=0)


# --------------------------------------------------------------------------- Markdown and CLI


def _fmt(v, pct: bool = False) -> str:
    if v is None:
        return "–"
    if isinstance(v, str):
        return v
    return f"{100 * v:.1f}" if pct else f"{v:.1f}"


def metrics_markdown(m: dict) -> str:
    """A short Markdown report of a ``metrics.json`` object."""
    t = m["at_threshold"]
    lines = [f"# Real photos: {m['set']}", "",
             f"Weights: `{m.get('weights')}`; {m['n_images']} images, {m['n_gt']} GT ({m['split_kind']}), "
             f"{m['n_predictions']} predictions at the model's own score threshold"
             + ("; horizontal-flip test-time augmentation (`--flip-tta`)." if m.get("settings", {}).get("flip_tta")
                else "."), "",
             f"## At score >= {t['score_thresh']:g}, box IoU >= {t['iou']:g} ({t['boxes']})", "",
             "| precision | recall | F1 | TP | FP | FN | ignored GT (slivers) | median centre error (px) "
             "| (fraction of radius) |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
             f"| {_fmt(t['precision'], True)} | {_fmt(t['recall'], True)} | {_fmt(t['f1'], True)} | {t['tp']} | "
             f"{t['fp']} | {t['fn']} | {t['ignored_gt']} | {_fmt(t.get('median_center_error_px'))} | "
             f"{_fmt_frac(t.get('median_center_error_frac_radius'))} |",
             "", "Precision, recall and F1 in percent.", "",
             "## Box AP (all scores)", "", "| AP<sub>50</sub> | AP<sub>75</sub> | AP<sub>50:95</sub> |",
             "|---:|---:|---:|",
             "| " + " | ".join(_fmt(m["box_ap"][k]) for k in ("AP50", "AP75", "AP50:95")) + " |", ""]
    em = m.get("ellipse_metrics")
    if em:
        from .metrics import _header

        keys = list(em)
        lines += ["## The paper's metrics over ellipse IoU (ROF preset, all scores)", "",
                  "| " + " | ".join(_header(k) for k in keys) + " |", "|" + "|".join("---:" for _ in keys) + "|",
                  "| " + " | ".join(_fmt(em[k]) for k in keys) + " |", ""]
    if m.get("orientation"):
        lines += [f"Orientation: {m['orientation']}.", ""]
    tm = m["timing"]
    lines += [f"Timing: {_fmt_s(tm['seconds_per_image'])} s per image in `predict` on {tm.get('device')}; "
              f"working scale mean {_fmt_s(tm['mean_scale'])} (min {_fmt_s(tm['min_scale'])}, "
              f"max {_fmt_s(tm['max_scale'])}).", ""]
    return "\n".join(lines)


def _fmt_frac(v) -> str:
    return "–" if v is None else f"{v:.3f}"


def _fmt_s(v) -> str:
    return "–" if v is None else f"{v:.3g}"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m eval real-photos", description=__doc__.split("\n")[0])
    p.add_argument("--weights", help="weights .safetensors (default: the shipped weights)")
    p.add_argument("--set", required=True,
                   help="a split's annotations.json (e.g. ../shared/data/real/acfr_apples/val/annotations.json)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--score-thresh", type=float, default=0.5,
                   help="score threshold of precision/recall/F1 and the figure (0.5)")
    p.add_argument("--iou", type=float, default=0.5, help="box IoU of a match for precision/recall/F1 (0.5)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--scale", type=float, help="fixed working scale (model px per input px); default automatic")
    g.add_argument("--fruit-px", type=float, help="the fruit's typical diameter in input px (sets the scale)")
    p.add_argument("--flip-tta", action="store_true", help=FLIP_TTA_HELP)
    p.add_argument("--figure", type=int, default=0, metavar="N", help="draw N images into DIR/detections.png")
    p.add_argument("--batch-size", type=int, default=8, help="images (or tiles) per forward pass (default 8)")
    p.add_argument("--device", help="cpu or cuda (default: cuda when available)")
    p.add_argument("--max-images", type=int, help="only the split's first N images (quick checks)")
    return p


def _check_args(args) -> None:
    if not 0.0 <= args.score_thresh <= 1.0:
        raise InputError("command line", "--score-thresh", None, "must be in [0, 1]")
    if not 0.0 < args.iou <= 1.0:
        raise InputError("command line", "--iou", None, "must be in (0, 1]")
    for name, v in (("--scale", args.scale), ("--fruit-px", args.fruit_px)):
        if v is not None and not (math.isfinite(v) and v > 0):
            raise InputError("command line", name, None, "must be > 0")
    if args.figure < 0:
        raise InputError("command line", "--figure", None, "must be >= 0")
    if args.batch_size < 1:
        raise InputError("command line", "--batch-size", None, "must be >= 1")
    if args.max_images is not None and args.max_images < 1:
        raise InputError("command line", "--max-images", None, "must be >= 1")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    out = Path(args.out)

    def body() -> int:
        _check_args(args)
        from detector.dataset import read_ellipse_coco
        from detector.inference import EllipseDetector

        from .detector_eval import command_line, sha256_prefix

        records = read_ellipse_coco(args.set, require_ellipse=False)
        if args.max_images is not None:
            records = records[:args.max_images]
        split_kind(records)  # refuse a mixed split before running the model
        det = EllipseDetector.load(args.weights, device=args.device)
        results, timing = run_detector(det, records, args.batch_size, args.scale, args.fruit_px, flip=args.flip_tta)
        timing["device"] = str(det.device)
        metrics = evaluate(args.set, records, results, args.score_thresh, args.iou)
        wpath = getattr(det, "weights_path", None)
        metrics.update({"weights": None if wpath is None else str(wpath),
                        "weights_sha256": sha256_prefix(wpath) if wpath is not None and Path(wpath).is_file() else None,
                        "budget": weights_budget(getattr(det, "metadata", None)),
                        "settings": {"score_thresh": args.score_thresh, "iou": args.iou, "scale": args.scale,
                                     "flip_tta": args.flip_tta,
                                     "fruit_px": args.fruit_px, "preset": ROF_PRESET, "sliver_px": SLIVER_PX,
                                     "max_images": args.max_images},
                        "timing": timing,
                        "command": command_line(["-m", "eval", "real-photos", *(argv or sys.argv[2:])])})
        figure = detections_figure(records, results, args.figure, args.score_thresh) if args.figure else None
        try:
            from .coco_io import write_png_atomic

            out.mkdir(parents=True, exist_ok=True)
            atomic_write_json(out / "predictions.json", results)
            atomic_write_json(out / "metrics.json", metrics)
            atomic_write_text(out / "metrics.md", metrics_markdown(metrics))
            if figure is not None:
                write_png_atomic(out / "detections.png", figure)
        except OSError as e:
            print(f"error: cannot write {e.filename or out}: {e.strerror}", file=sys.stderr)
            return 1
        t = metrics["at_threshold"]
        em = metrics["ellipse_metrics"] or {}
        print(f"{metrics['n_images']} images: P {_fmt(t['precision'], True)} R {_fmt(t['recall'], True)} "
              f"F1 {_fmt(t['f1'], True)} (score >= {args.score_thresh:g}, IoU >= {args.iou:g}); box AP50 "
              f"{_fmt(metrics['box_ap']['AP50'])}; AP_star {_fmt(em.get('AP_star'))}; "
              f"{_fmt_s(timing['seconds_per_image'])} s/image; mean scale {_fmt_s(timing['mean_scale'])} -> {out}")
        return 0

    return run_command("python -m eval real-photos", body)


if __name__ == "__main__":
    sys.exit(main())
