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

import json
import os
from dataclasses import dataclass, field

import numpy as np

from quadric_slam.detection_metrics import ImageDetections, Similarity, detection_metrics, threshold_range
from quadric_slam.ellipse import normalize_ellipses
from quadric_slam.errors import InputError
from quadric_slam.json_fields import json_id
from quadric_slam.json_fields import number as json_number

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


# --------------------------------------------------------------------------- validation helpers


def _ellipse(value, file, entry):
    if not isinstance(value, (list, tuple)) or len(value) != 5:
        raise InputError(file, entry, "ellipse", "must be [cx, cy, a, b, theta]")
    cx, cy, a, b, th = (json_number(v, file, entry, f"ellipse[{k}]") for k, v in enumerate(value))
    for k, v in ((2, a), (3, b)):
        if v <= 0:
            raise InputError(file, entry, f"ellipse[{k}]", f"semi-axis must be > 0, got {v!r}")
    return [cx, cy, a, b, th]


def _read_json(path: str | os.PathLike):
    path = str(path)
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except FileNotFoundError:
        raise InputError(path, None, None, "no such file") from None
    except json.JSONDecodeError as e:
        raise InputError(path, None, None, f"not valid JSON ({e.msg} at line {e.lineno})") from None
    except UnicodeDecodeError as e:
        raise InputError(path, None, None, f"not UTF-8 text (byte {e.start}), so not a JSON file") from None
    except (ValueError, RecursionError) as e:  # an integer past Python's 4300-digit limit, nesting too deep
        raise InputError(path, None, None, f"not valid JSON ({str(e).splitlines()[0][:100]})") from None
    except OSError as e:
        raise InputError(path, None, None, f"cannot read ({e.strerror})") from None


def _stack(rows: list, width: int) -> np.ndarray:
    return np.asarray(rows, float).reshape(-1, width)


# --------------------------------------------------------------------------- ground truth


def parse_ground_truth(data, source: str = "SET.json") -> GroundTruthSet:
    """Validate a parsed COCO+ellipse set."""
    if not isinstance(data, dict):
        raise InputError(source, None, None, "must be a COCO object with images and annotations")
    images = data.get("images")
    if not isinstance(images, list):
        raise InputError(source, None, "images", "missing or not a list")
    anns = data.get("annotations")
    if not isinstance(anns, list):
        raise InputError(source, None, "annotations", "missing or not a list")
    ids, names, sizes, seen_ids = [], {}, {}, set()
    for i, im in enumerate(images):
        entry = f"images[{i}]"
        if not isinstance(im, dict) or "id" not in im:
            raise InputError(source, entry, "id", "missing")
        iid = json_id(im["id"], source, entry, "id")
        if iid in seen_ids:
            raise InputError(source, entry, "id", f"duplicate image id {iid!r}")
        ids.append(iid)
        seen_ids.add(iid)
        if "file_name" in im:
            if not isinstance(im["file_name"], str):
                raise InputError(source, entry, "file_name", "must be a string")
            names[iid] = im["file_name"]
        if "width" in im or "height" in im:
            w = json_number(im.get("width"), source, entry, "width", positive=True)
            h = json_number(im.get("height"), source, entry, "height", positive=True)
            sizes[iid] = (int(w), int(h))
    cats = data.get("categories", [])
    cat_ids = []
    if isinstance(cats, list):
        for i, c in enumerate(cats):
            if isinstance(c, dict) and "id" in c:
                cat_ids.append(json_id(c["id"], source, f"categories[{i}]", "id"))
    known = set(ids)
    per_e = {iid: [] for iid in ids}
    per_c = {iid: [] for iid in ids}
    per_i = {iid: [] for iid in ids}
    for i, ann in enumerate(anns):
        entry = f"annotations[{i}]"
        if not isinstance(ann, dict):
            raise InputError(source, entry, None, "must be an object")
        if "image_id" not in ann:
            raise InputError(source, entry, "image_id", "missing")
        iid = json_id(ann["image_id"], source, entry, "image_id")
        if iid not in known:
            raise InputError(source, entry, "image_id", f"unknown image id {iid!r}")
        if "ellipse" not in ann:
            raise InputError(source, entry, "ellipse", "missing")
        per_e[iid].append(_ellipse(ann["ellipse"], source, entry))
        cat = ann.get("category_id", cat_ids[0] if len(cat_ids) == 1 else None)
        if cat is None:
            raise InputError(source, entry, "category_id", "missing (the set has several or no categories)")
        cat = json_id(cat, source, entry, "category_id")
        if cat not in cat_ids:
            cat_ids.append(cat)
        per_c[iid].append(cat)
        crowd = ann.get("iscrowd", 0)
        if crowd not in (0, 1, True, False):
            raise InputError(source, entry, "iscrowd", f"must be 0 or 1, got {crowd!r}")
        per_i[iid].append(bool(crowd))
    ordered = sorted(ids, key=lambda x: (isinstance(x, str), x))  # pycocotools' sorted image ids
    gt = GroundTruthSet(source, ordered, names, sizes, cat_ids)
    index = {c: k for k, c in enumerate(cat_ids)}
    for iid in ordered:
        gt.ellipses[iid] = normalize_ellipses(_stack(per_e[iid], 5))
        gt.categories[iid] = np.array([index[c] for c in per_c[iid]], int)
        gt.ignore[iid] = np.array(per_i[iid], bool)
    return gt


def load_ground_truth(path: str | os.PathLike) -> GroundTruthSet:
    """Read and validate a COCO+ellipse set file."""
    return parse_ground_truth(_read_json(path), str(path))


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
            rows.append((iid, _ellipse(p["ellipse"], source, entry), json_number(p["score"], source, entry, "score"),
                         _category_index(gt, p, source, entry)))
    elif isinstance(data, dict) and isinstance(data.get("views"), list):
        exact, base = _image_by_name(gt)
        seen = set()
        for v, view in enumerate(data["views"]):
            ventry = f"views[{v}]"
            if not isinstance(view, dict) or not isinstance(view.get("image"), str):
                raise InputError(source, ventry, "image", "missing or not a string")
            name = view["image"]
            iid = exact.get(name)
            if iid is None:
                hits = base.get(os.path.basename(name), [])
                if len(hits) != 1:
                    why = "names several images" if hits else f"matches no images[].file_name in {gt.source}"
                    raise InputError(source, ventry, "image", f"{name!r} {why}")
                iid = hits[0]
            if iid in seen:
                raise InputError(source, ventry, "image", f"{name!r} is listed twice")
            seen.add(iid)
            dets = view.get("detections", [])
            if not isinstance(dets, list):
                raise InputError(source, ventry, "detections", "must be a list")
            for k, d in enumerate(dets):
                entry = f"{ventry}.detections[{k}]"
                if not isinstance(d, dict):
                    raise InputError(source, entry, None, "must be an object")
                if "ellipse" not in d:
                    raise InputError(source, entry, "ellipse", "missing")
                score = json_number(d["score"], source, entry, "score") if "score" in d else 1.0
                rows.append((iid, _ellipse(d["ellipse"], source, entry), score, _category_index(gt, d, source, entry)))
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
        preds.ellipses[iid] = normalize_ellipses(_stack(es, 5))
        preds.scores[iid] = np.asarray(ss, float)
        preds.categories[iid] = np.asarray(cs, int)
    return preds


def load_predictions(path: str | os.PathLike, gt: GroundTruthSet) -> Predictions:
    """Read and validate a predictions file against ``gt``."""
    return parse_predictions(_read_json(path), gt, str(path))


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
