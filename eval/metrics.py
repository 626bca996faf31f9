"""2D metrics of a predictions file against a COCO+ellipse set (the paper's Tables SOE/SOF/ROF).

Reading and validating the files, turning them into per-image arrays and
calling the engine in :mod:`quadric_slam.detection_metrics` (which holds the
matching rule, AP, MR and the key names); plus the Markdown table.

Ground truth (DESIGN.md): COCO JSON with ``images`` (``id``; ``file_name``,
``width``, ``height``), ``annotations`` (``image_id``, ``ellipse`` =
whole object, ``bbox`` = visible part, ``visibility``, optional
``category_id``, ``iscrowd`` (absent = 0; crowd annotations are COCO ignore
regions) and RLE ``segmentation``) and ``categories``.

Predictions: the COCO results form with ``ellipse`` (a list of
``{"image_id", "ellipse", "score", ["category_id"], ["bbox"]}``), or a
``detections.json`` (``{"views": [{"image", "detections": [...]}]}``) whose
``image`` names are matched to ``images[].file_name`` (exactly, else by base
name). A detections.json ``score`` is optional (missing = 1.0). Where a
prediction has no ``category_id`` the set must have exactly one category.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from detector.coco_format import (EllipseCocoSet, ellipse_value, parse_ellipse_coco, read_ellipse_coco_set,
                                  read_json_file)
from quadric_slam.detection_metrics import ImageDetections, Similarity, detection_metrics, threshold_range
from quadric_slam.errors import InputError
from quadric_slam.json_fields import json_id
from quadric_slam.json_fields import number as json_number
from quadric_slam.scene_io import parse_detections

#: The paper's settings: (IoU range, AP^Theta angle range, MR^Theta angle range, default IoU).
#: SOE (Table SOE caption): AP*, MR* over 0.75:0.95; AP^Theta 10:2 step 2 deg,
#: MR^Theta 5:1 step 1 deg, default IoU 0.75. SOF/ROF: 0.70:0.90; AP^Theta 45:5
#: step 10 deg (MR^Theta the same; the captions give none), default IoU 0.70.
PRESETS = {
    "soe": {"iou_range": (0.75, 0.95, 0.05), "angle_range_deg": (10, 2, 2),
            "mr_angle_range_deg": (5, 1, 1), "default_iou": 0.75},
    "sof": {"iou_range": (0.70, 0.90, 0.05), "angle_range_deg": (45, 5, 10),
            "mr_angle_range_deg": (45, 5, 10), "default_iou": 0.70},
}
#: Appendix "MR over Bounding-Box IoU": MR_{70:5:90} on every data set.
BOX_IOU_RANGE = (0.70, 0.90, 0.05)


@dataclass
class GroundTruthSet:
    """A validated COCO+ellipse set, per image in increasing id order."""

    source: str
    image_ids: list
    file_names: dict               # image id -> file_name (where given)
    sizes: dict                    # image id -> (width, height) (where given)
    category_ids: list
    ellipses: dict = field(default_factory=dict)    # image id -> (G, 5)
    categories: dict = field(default_factory=dict)  # image id -> (G,) int
    ignore: dict = field(default_factory=dict)      # image id -> (G,) bool


@dataclass
class Predictions:
    """Validated predictions grouped by image id."""

    source: str
    ellipses: dict   # image id -> (D, 5)
    scores: dict     # image id -> (D,)
    categories: dict  # image id -> (D,) int


# --------------------------------------------------------------------------- ground truth


def _stack(rows: list, width: int) -> np.ndarray:
    return np.asarray(rows, float).reshape(-1, width)


def ground_truth_from_set(coco: EllipseCocoSet) -> GroundTruthSet:
    """The metrics' view of a validated set: per image (increasing id, as pycocotools) its whole
    ellipses, category indices and ignore flags (``iscrowd``). An annotation without
    ``category_id`` takes the set's only category; :class:`InputError` when it has several or none."""
    source = coco.source
    cat_ids = list(coco.category_ids)
    names = {im.id: im.file_name for im in coco.images if im.file_name is not None}
    sizes = {im.id: (im.width, im.height) for im in coco.images if im.width is not None}
    per = {im.id: ([], [], []) for im in coco.images}
    default = cat_ids[0] if len(cat_ids) == 1 else None
    for a in coco.annotations:
        cat = a.category_id if a.category_id is not None else default
        if cat is None:
            raise InputError(source, f"annotations[{a.index}]", "category_id",
                             "missing (the set has several or no categories)")
        if cat not in cat_ids:
            cat_ids.append(cat)
        e, c, i = per[a.image_id]
        e.append(a.ellipse)
        c.append(cat)
        i.append(a.iscrowd)
    ordered = sorted(per, key=lambda x: (isinstance(x, str), x))  # pycocotools' sorted image ids
    gt = GroundTruthSet(source, ordered, names, sizes, cat_ids)
    index = {c: k for k, c in enumerate(cat_ids)}
    for iid in ordered:
        e, c, i = per[iid]
        gt.ellipses[iid] = _stack(e, 5)
        gt.categories[iid] = np.array([index[k] for k in c], int)
        gt.ignore[iid] = np.array(i, bool)
    return gt


def parse_ground_truth(data, source: str = "SET.json") -> GroundTruthSet:
    """Validate a parsed COCO+ellipse set (:func:`detector.coco_format.parse_ellipse_coco`: every
    annotation needs its ``ellipse``)."""
    return ground_truth_from_set(parse_ellipse_coco(data, source))


def load_ground_truth(path: str | os.PathLike) -> GroundTruthSet:
    """Read and validate a COCO+ellipse set file."""
    return ground_truth_from_set(read_ellipse_coco_set(path))


# --------------------------------------------------------------------------- predictions


def _category_index(gt: GroundTruthSet, pred: dict, source: str, entry: str) -> int:
    if "category_id" in pred:
        cat = json_id(pred["category_id"], source, entry, "category_id")
        if cat not in gt.category_ids:
            raise InputError(source, entry, "category_id", f"unknown category {cat!r}")
        return gt.category_ids.index(cat)
    if len(gt.category_ids) > 1:
        raise InputError(source, entry, "category_id", "missing (the set has several categories)")
    return 0


def _image_by_name(gt: GroundTruthSet) -> tuple[dict, dict]:
    exact = {name: iid for iid, name in gt.file_names.items()}
    base: dict = {}
    for iid, name in gt.file_names.items():
        base.setdefault(os.path.basename(name), []).append(iid)
    return exact, base


def parse_predictions(data, gt: GroundTruthSet, source: str = "PRED.json") -> Predictions:
    """Validate parsed predictions (COCO results list or detections.json) against ``gt``."""
    rows: list = []  # (image id, ellipse, score, category index)
    if isinstance(data, list):
        known = set(gt.image_ids)
        for i, p in enumerate(data):
            entry = f"[{i}]"
            if not isinstance(p, dict):
                raise InputError(source, entry, None, "must be an object")
            for name in ("image_id", "ellipse", "score"):
                if name not in p:
                    raise InputError(source, entry, name, "missing")
            iid = json_id(p["image_id"], source, entry, "image_id")
            if iid not in known:
                raise InputError(source, entry, "image_id", f"unknown image id {iid!r} (not in {gt.source})")
            rows.append((iid, ellipse_value(p["ellipse"], source, entry),
                         json_number(p["score"], source, entry, "score"), _category_index(gt, p, source, entry)))
    elif isinstance(data, dict) and isinstance(data.get("views"), list):
        exact, base = _image_by_name(gt)
        views = data["views"]
        # the one detections.json validator; the views keep their order and their names are unique
        for v, (name, dets) in enumerate(parse_detections(data, source).items()):
            ventry = f"views[{v}]"
            iid = exact.get(name, exact.get(views[v]["image"]))
            if iid is None:
                hits = base.get(os.path.basename(name), [])
                if len(hits) != 1:
                    why = "names several images" if hits else f"matches no images[].file_name in {gt.source}"
                    raise InputError(source, ventry, "image", f"{views[v]['image']!r} {why}")
                iid = hits[0]
            for k, (d, raw) in enumerate(zip(dets, views[v]["detections"])):
                score = 1.0 if d.score is None else float(d.score)
                rows.append((iid, d.ellipse, score, _category_index(gt, raw, source, f"{ventry}.detections[{k}]")))
    else:
        raise InputError(source, None, None,
                         "must be a COCO results list or a detections.json object with 'views'")
    preds = Predictions(source, {}, {}, {})
    grouped: dict = {iid: ([], [], []) for iid in gt.image_ids}
    for iid, e, s, c in rows:
        grouped[iid][0].append(e)
        grouped[iid][1].append(s)
        grouped[iid][2].append(c)
    for iid, (es, ss, cs) in grouped.items():
        preds.ellipses[iid] = _stack(es, 5)
        preds.scores[iid] = np.asarray(ss, float)
        preds.categories[iid] = np.asarray(cs, int)
    return preds


def load_predictions(path: str | os.PathLike, gt: GroundTruthSet) -> Predictions:
    """Read and validate a predictions file against ``gt``."""
    return parse_predictions(read_json_file(path), gt, str(path))


# --------------------------------------------------------------------------- metrics


def image_detections(gt: GroundTruthSet, preds: Predictions) -> list[ImageDetections]:
    """Per-image arrays for the engine, in increasing image id order."""
    out = []
    for iid in gt.image_ids:
        w, h = gt.sizes.get(iid, (None, None))
        out.append(ImageDetections(
            gt_ellipses=gt.ellipses[iid], pred_ellipses=preds.ellipses[iid], pred_scores=preds.scores[iid],
            gt_ignore=gt.ignore[iid], gt_categories=gt.categories[iid], pred_categories=preds.categories[iid],
            width=w, height=h, key=iid))
    return out


def _thresholds(rng) -> np.ndarray:
    return threshold_range(*rng) if len(rng) == 3 else np.asarray(rng, float)


def compute_metrics(gt_set, predictions, iou_range=(0.75, 0.95, 0.05), angle_range_deg=(10, 2, 2),
                    default_iou: float | None = None, *, mr_angle_range_deg=None,
                    box_iou_range=BOX_IOU_RANGE, max_dets: int = 100,
                    similarity: Similarity | None = None) -> dict:
    """The metrics dict (percent; see :func:`quadric_slam.detection_metrics.detection_metrics`).

    ``gt_set``: a :class:`GroundTruthSet` or a parsed COCO dict; ``predictions``:
    :class:`Predictions` or the parsed predictions. Ranges are ``(start, stop,
    step)``, both ends included; ``default_iou`` (for AP^Theta/MR^Theta)
    defaults to the first IoU threshold; ``mr_angle_range_deg`` to
    ``angle_range_deg``. ``similarity`` replaces ellipse IoU as the match
    criterion of AP/MR/AP^Theta/MR^Theta/AP50:95 (e.g. mask IoU); MRbox always
    uses the IoU of the ellipses' enclosing boxes.
    """
    gt = gt_set if isinstance(gt_set, GroundTruthSet) else parse_ground_truth(gt_set)
    preds = predictions if isinstance(predictions, Predictions) else parse_predictions(predictions, gt)
    return detection_metrics(
        image_detections(gt, preds), _thresholds(iou_range), _thresholds(angle_range_deg), default_iou,
        None if mr_angle_range_deg is None else _thresholds(mr_angle_range_deg),
        None if box_iou_range is None else _thresholds(box_iou_range),
        similarity=similarity, max_dets=max_dets)


def _header(key: str) -> str:
    """Column title in the paper's notation (AP_75, MR^Θ_4, ...)."""
    names = {"AP_star": "AP<sub>★</sub>", "MR_star": "MR<sub>★</sub>",
             "AP_theta_star": "AP<sup>Θ</sup><sub>★</sub>", "MR_theta_star": "MR<sup>Θ</sup><sub>★</sub>",
             "MRbox_star": "MR<sub>★</sub> (box IoU)", "AP50:95": "AP<sub>50:95</sub>"}
    if key in names:
        return names[key]
    prefix, _, thr = key.partition("@")
    if prefix in ("AP", "MR", "MRbox"):
        sub = f"{round(float(thr) * 100):d}"
        return f"{prefix[:2]}<sub>{sub}</sub>" + (" (box IoU)" if prefix == "MRbox" else "")
    if prefix in ("APtheta", "MRtheta"):
        return f"{prefix[:2]}<sup>Θ</sup><sub>{thr}</sub>"
    return key


def metrics_markdown(metrics: dict, method: str = "predictions") -> str:
    """A Markdown table (one row, one column per metric, one decimal as the paper)."""
    keys = list(metrics)
    head = "| Method | " + " | ".join(_header(k) for k in keys) + " |"
    rule = "|---|" + "|".join("---:" for _ in keys) + "|"
    row = f"| {method} | " + " | ".join("–" if metrics[k] is None else f"{metrics[k]:.1f}" for k in keys) + " |"
    note = ("\nAP higher is better, MR lower is better; percent. ★: mean over the thresholds shown; "
            "Θ: angle criterion (degrees) at the default IoU.\n")
    return "\n".join([head, rule, row]) + "\n" + note
