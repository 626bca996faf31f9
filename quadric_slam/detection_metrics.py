"""The paper's 2D detection metrics (Sec. V-C): AP, MR, AP^Theta and MR^Theta.

A pure-numpy engine (plus :mod:`quadric_slam.iou` for ellipse IoU). It lives in
the bottom layer so the detector's training loop can validate with it; the
file loading and the ``python -m eval metrics`` command are in ``eval.metrics``.

Matching (COCO's rule, per image and category): predictions are sorted by
score (stable, highest first) and at most ``max_dets`` are kept; each
prediction in turn takes the *unmatched* ground truth with the highest
similarity ``>= threshold`` (on ties the later GT, as pycocotools does).
Ground truth flagged ``ignore`` (COCO ``iscrowd``) is only taken when no
ordinary GT qualifies, may be taken many times, and a prediction matched to
it is left out of the counts.

The angle criterion of AP^Theta / MR^Theta is part of the match condition: a
pair qualifies only when its IoU is ``>= iou`` *and* its axis-angle error
(modulo pi) is ``<= angle``. So a prediction whose IoU or angle fails against
every unmatched GT is a false positive (the paper: "a false positive if its
ellipse IoU is less than the default IoU or its angle error is greater than
the threshold"). With an angle threshold of 90 degrees or more this is
exactly the IoU-only match.

* AP: COCO's 101-point interpolated AP (precision envelope sampled at recall
  ``linspace(0, 1, 101)``), identical to pycocotools given the same
  similarities.
* MR: log-average miss rate (Dollar et al., Caltech ``compRoc``): miss rate
  ``1 - recall`` against FPPI over all images, sampled at
  ``logspace(-2, 0, 9)`` FPPI taking, at each reference, the point with the
  largest FPPI ``<= ref`` (before any detection, miss rate 1), averaged as
  ``exp(mean(log(max(mr, 1e-10))))``.

Values returned by the ``*_metrics`` functions are in percent (as the paper's
tables); undefined values (no ground truth) are ``None``. Angles in APIs are
radians except where a name ends in ``_deg``.
"""
from __future__ import annotations


from dataclasses import dataclass, field, replace
from typing import Callable, Sequence

import numpy as np

from .ellipse import abs_angle_difference, ellipse_area, ellipse_bbox
from .iou import ellipse_iou, ellipse_iou_matrix

#: Recall thresholds of COCO's interpolated AP.
COCO_RECALL_THRESHOLDS = np.linspace(0.0, 1.0, 101)
#: The 9 FPPI reference points of the log-average miss rate.
FPPI_REFERENCES = np.logspace(-2.0, 0.0, 9)
#: COCO's standard IoU thresholds 0.50:0.95.
COCO_IOU_THRESHOLDS = np.linspace(0.5, 0.95, 10)
DEFAULT_MAX_DETS = 100


@dataclass(frozen=True)
class ImageDetections:
    """One image's ground truth and predictions (any number of categories).

    ``gt_ellipses`` ``(G, 5)`` and ``pred_ellipses`` ``(D, 5)`` are whole-object
    ellipses ``(cx, cy, a, b, theta)`` in pixels; ``pred_scores`` ``(D,)``;
    ``gt_ignore`` ``(G,)`` marks COCO crowd/ignore regions; ``*_categories``
    are integer labels (default all 0; matching never crosses categories);
    ``width``/``height`` are the image size (needed only by mask similarity);
    ``key`` is the caller's image id, passed through to custom similarities.
    """

    gt_ellipses: np.ndarray
    pred_ellipses: np.ndarray
    pred_scores: np.ndarray
    gt_ignore: np.ndarray | None = None
    gt_categories: np.ndarray | None = None
    pred_categories: np.ndarray | None = None
    width: int | None = None
    height: int | None = None
    key: object = None


#: A similarity source: ``(image) -> (D, G)`` array in [0, 1], rows in the
#: image's own prediction order, columns in its GT order.
Similarity = Callable[[ImageDetections], np.ndarray]


def ellipse_iou_matrix_above(e1: np.ndarray, e2: np.ndarray, floor: float = 0.0) -> np.ndarray:
    """Ellipse IoU ``(N, M)``, computed only where it can reach ``floor``; elsewhere 0.

    The bound: the ellipses' intersection lies in their boxes' intersection
    ``I_box`` and in the smaller ellipse, so with ``I = min(I_box, A1, A2)``
    (``A = pi a b``) the IoU is at most ``I / (A1 + A2 - I)``. Pairs whose bound
    is under ``floor`` (less a 1e-3 margin for the polygon approximation) can
    never match at any threshold ``>= floor`` and are not clipped.
    """
    a = np.asarray(e1, float).reshape(-1, 5)
    b = np.asarray(e2, float).reshape(-1, 5)
    if floor <= 0.0:
        return ellipse_iou_matrix(a, b)
    out = np.zeros((len(a), len(b)))
    if len(a) == 0 or len(b) == 0:
        return out
    ba, bb = ellipse_bbox(a), ellipse_bbox(b)
    w = np.clip(np.minimum(ba[:, None, 2], bb[None, :, 2]) - np.maximum(ba[:, None, 0], bb[None, :, 0]), 0, None)
    h = np.clip(np.minimum(ba[:, None, 3], bb[None, :, 3]) - np.maximum(ba[:, None, 1], bb[None, :, 1]), 0, None)
    area_a, area_b = ellipse_area(a)[:, None], ellipse_area(b)[None, :]
    inter = np.minimum(w * h, np.minimum(area_a, area_b))
    bound = inter / (area_a + area_b - inter)
    i, j = np.nonzero((bound >= floor - 1e-3) & (inter > 0))
    if len(i):
        out[i, j] = ellipse_iou(a[i], b[j])
    return out


def ellipse_similarity(image: ImageDetections, floor: float = 0.0) -> np.ndarray:
    """Ellipse IoU of whole ellipses, ``(D, G)`` (the paper's matching criterion).

    Exact (to 1e-4) where it can reach ``floor``, 0 elsewhere (see
    :func:`ellipse_iou_matrix_above`).
    """
    return ellipse_iou_matrix_above(image.pred_ellipses, image.gt_ellipses, floor)


def _broadcast_box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of boxes ``[..., 4]`` (``[x0, y0, x1, y1]``) that broadcast against each other."""
    w = np.clip(np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]), 0, None)
    h = np.clip(np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]), 0, None)
    inter = w * h
    area_a = (a[..., 2] - a[..., 0]) * (a[..., 3] - a[..., 1])
    area_b = (b[..., 2] - b[..., 0]) * (b[..., 3] - b[..., 1])
    union = area_a + area_b - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def box_iou_matrix(boxes1: np.ndarray, boxes2: np.ndarray) -> np.ndarray:
    """IoU of axis-aligned boxes ``[x0, y0, x1, y1]``, ``(N, 4)`` x ``(M, 4)`` -> ``(N, M)``."""
    a = np.asarray(boxes1, float).reshape(-1, 4)
    b = np.asarray(boxes2, float).reshape(-1, 4)
    return _broadcast_box_iou(a[:, None, :], b[None, :, :])


def paired_box_iou(boxes1: np.ndarray, boxes2: np.ndarray) -> np.ndarray:
    """IoU of each box of ``boxes1`` with the box in the same row of ``boxes2``, ``(N, 4)`` x ``(N, 4)`` -> ``(N,)``."""
    return _broadcast_box_iou(np.asarray(boxes1, float).reshape(-1, 4), np.asarray(boxes2, float).reshape(-1, 4))


def ellipse_box_similarity(image: ImageDetections) -> np.ndarray:
    """IoU of the ellipses' enclosing boxes (Eq. 4), for "MR over bounding-box IoU"."""
    return box_iou_matrix(ellipse_bbox(image.pred_ellipses.reshape(-1, 5)),
                          ellipse_bbox(image.gt_ellipses.reshape(-1, 5)))


def mask_iou_matrix(masks1: np.ndarray, masks2: np.ndarray) -> np.ndarray:
    """IoU of boolean masks ``(N, H, W)`` x ``(M, H, W)`` -> ``(N, M)`` (0 where both empty)."""
    a = np.asarray(masks1, bool).reshape(len(masks1), -1).astype(np.float32)
    b = np.asarray(masks2, bool).reshape(len(masks2), -1).astype(np.float32)
    inter = (a @ b.T).astype(float)
    union = a.sum(1)[:, None] + b.sum(1)[None, :] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def ellipse_mask_similarity(image: ImageDetections) -> np.ndarray:
    """IoU of the ellipses rasterised on the image (parts outside the image are cut off)."""
    from .iou import rasterize_ellipse

    if image.width is None or image.height is None:
        raise ValueError("mask similarity needs the image width and height")
    masks = [np.stack([rasterize_ellipse(e, image.width, image.height) for e in arr])
             if len(arr) else np.zeros((0, image.height, image.width), bool)
             for arr in (image.pred_ellipses.reshape(-1, 5), image.gt_ellipses.reshape(-1, 5))]
    return mask_iou_matrix(*masks)


# --------------------------------------------------------------------------- matching


@dataclass(frozen=True)
class Criteria:
    """A set of ``T`` match criteria: IoU thresholds and angle thresholds (radians, ``inf`` = none)."""

    iou: np.ndarray
    angle: np.ndarray

    @staticmethod
    def of(iou_thresholds, angle_thresholds=None) -> "Criteria":
        iou = np.atleast_1d(np.asarray(iou_thresholds, float))
        angle = np.full_like(iou, np.inf) if angle_thresholds is None else np.atleast_1d(
            np.asarray(angle_thresholds, float))
        iou, angle = np.broadcast_arrays(iou, angle)
        return Criteria(iou.copy(), angle.copy())


def match_sorted_detections(similarity: np.ndarray, criteria: Criteria,
                            gt_ignore: np.ndarray | None = None,
                            angle_error: np.ndarray | None = None,
                            allowed: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Greedy COCO matching of score-sorted predictions, for every criterion at once.

    ``similarity`` and ``angle_error`` (radians) are ``(D, G)`` with rows sorted
    by decreasing score; ``allowed`` ``(D, G)`` bool forbids pairs (e.g. across
    categories). Returns ``matched`` and ``ignored``, both ``(T, D)`` bool: a
    prediction is a true positive where ``matched & ~ignored``, a false positive
    where ``~matched``, and left out where ``ignored``.
    """
    sim = np.asarray(similarity, float)
    d, g = sim.shape
    t = len(criteria.iou)
    matched = np.zeros((t, d), bool)
    ignored = np.zeros((t, d), bool)
    if d == 0 or g == 0:
        return matched, ignored
    ig = np.zeros(g, bool) if gt_ignore is None else np.asarray(gt_ignore, bool)
    thr = np.minimum(criteria.iou, 1 - 1e-10)[:, None]  # as pycocotools
    ok = sim[:, None, :] >= thr[None]  # (D, T, G)
    if angle_error is not None:
        ok &= np.asarray(angle_error, float)[:, None, :] <= criteria.angle[None, :, None]
    if allowed is not None:
        ok &= np.asarray(allowed, bool)[:, None, :]
    taken = np.zeros((t, g), bool)
    rows = np.arange(t)
    pools = (~ig, ig) if ig.any() else (None,)  # ordinary GT first, ignore regions only as a fallback
    for i in np.nonzero(ok.any(axis=(1, 2)))[0]:
        cand = ok[i] & (~taken | ig[None])  # crowd GT may be reused
        for pool in pools:
            c = cand if pool is None else cand & pool[None] & ~matched[:, i][:, None]
            if not c.any():
                continue
            score = np.where(c, sim[i][None], -np.inf)
            best = g - 1 - np.argmax(score[:, ::-1], axis=1)  # last of the maxima
            hit = c.any(axis=1)
            matched[hit, i] = True
            ignored[hit, i] = ig[best[hit]]
            taken[rows[hit], best[hit]] = True
    return matched, ignored


# --------------------------------------------------------------------------- curves


def average_precision(scores: np.ndarray, is_tp: np.ndarray, n_gt: int,
                      recall_thresholds: np.ndarray = COCO_RECALL_THRESHOLDS) -> float:
    """COCO interpolated AP (fraction in [0, 1]) of pooled detections; ``nan`` when ``n_gt == 0``.

    ``scores`` and ``is_tp`` (``(N,)``) exclude ignored detections; ties in
    score keep the given order (stable sort), as pycocotools.
    """
    if n_gt <= 0:
        return float("nan")
    order = np.argsort(-np.asarray(scores, float), kind="mergesort")
    tp = np.asarray(is_tp, bool)[order]
    tp_sum = np.cumsum(tp, dtype=float)
    fp_sum = np.cumsum(~tp, dtype=float)
    recall = tp_sum / n_gt
    precision = tp_sum / (tp_sum + fp_sum + np.spacing(1))
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    idx = np.searchsorted(recall, recall_thresholds, side="left")
    q = np.zeros(len(idx))
    valid = idx < len(envelope)
    q[valid] = envelope[idx[valid]]
    return float(np.mean(q))


def log_average_miss_rate(scores: np.ndarray, is_tp: np.ndarray, n_gt: int, n_images: int,
                          fppi_references: np.ndarray = FPPI_REFERENCES) -> float:
    """Dollar et al.'s log-average miss rate (fraction in [0, 1]); ``nan`` when ``n_gt == 0``.

    At each reference FPPI, the miss rate of the last point (detections by
    decreasing score) with FPPI ``<=`` the reference; before the first
    detection the miss rate is 1.
    """
    if n_gt <= 0 or n_images <= 0:
        return float("nan")
    order = np.argsort(-np.asarray(scores, float), kind="mergesort")
    tp = np.asarray(is_tp, bool)[order]
    fppi = np.concatenate([[-np.inf], np.cumsum(~tp) / n_images])
    miss = np.concatenate([[1.0], 1.0 - np.cumsum(tp) / n_gt])
    idx = np.searchsorted(fppi, fppi_references, side="right") - 1
    return float(np.exp(np.mean(np.log(np.maximum(miss[idx], 1e-10)))))


def precision_recall_curve(scores: np.ndarray, is_tp: np.ndarray, n_gt: int) -> tuple[np.ndarray, np.ndarray]:
    """``(recall, precision)`` after each detection by decreasing score (fractions), with
    precision replaced by its monotone envelope (what COCO's AP integrates)."""
    order = np.argsort(-np.asarray(scores, float), kind="mergesort")
    tp = np.asarray(is_tp, bool)[order]
    tp_sum = np.cumsum(tp, dtype=float)
    precision = tp_sum / np.maximum(np.arange(1, len(tp) + 1, dtype=float), 1.0)
    envelope = np.maximum.accumulate(precision[::-1])[::-1] if len(tp) else precision
    return tp_sum / max(n_gt, 1), envelope


def miss_rate_fppi_curve(scores: np.ndarray, is_tp: np.ndarray, n_gt: int,
                         n_images: int) -> tuple[np.ndarray, np.ndarray]:
    """``(fppi, miss_rate)`` after each detection by decreasing score (Dollar et al.'s curve, the
    one the log-average miss rate samples)."""
    order = np.argsort(-np.asarray(scores, float), kind="mergesort")
    tp = np.asarray(is_tp, bool)[order]
    return np.cumsum(~tp) / max(n_images, 1), 1.0 - np.cumsum(tp) / max(n_gt, 1)


# --------------------------------------------------------------------------- evaluation


@dataclass
class _Prepared:
    """One image after sorting, truncation and the similarity computations."""

    scores: np.ndarray
    categories: np.ndarray
    gt_categories: np.ndarray
    gt_ignore: np.ndarray
    similarity: dict = field(default_factory=dict)
    angle_error: np.ndarray | None = None


@dataclass
class MatchResult:
    """Pooled matches of all images for one criteria set: arrays over all kept detections."""

    criteria: Criteria
    scores: np.ndarray      # (N,)
    categories: np.ndarray  # (N,)
    matched: np.ndarray     # (T, N)
    ignored: np.ndarray     # (T, N)
    n_gt: dict              # category -> count of non-ignored GT
    n_images: int

    def _per_category(self, fn) -> np.ndarray:
        out = np.full(len(self.criteria.iou), np.nan)
        for ti in range(len(out)):
            vals = []
            for cat, n in self.n_gt.items():
                if n <= 0:
                    continue
                keep = (self.categories == cat) & ~self.ignored[ti]
                vals.append(fn(self.scores[keep], self.matched[ti, keep], n))
            out[ti] = np.mean(vals) if vals else np.nan
        return out

    def ap(self) -> np.ndarray:
        """AP per criterion (fraction), the mean over categories with ground truth."""
        return self._per_category(average_precision)

    def mr(self) -> np.ndarray:
        """Log-average miss rate per criterion (fraction), the mean over categories."""
        return self._per_category(lambda s, m, n: log_average_miss_rate(s, m, n, self.n_images))

    def curves(self, criterion: int = 0) -> dict[str, np.ndarray]:
        """Precision-recall and miss-rate-vs-FPPI curves of one criterion, all categories pooled:
        ``recall``, ``precision``, ``fppi``, ``miss_rate`` (fractions, one point per detection)."""
        keep = ~self.ignored[criterion]
        s, m = self.scores[keep], self.matched[criterion, keep]
        n = sum(self.n_gt.values())
        recall, precision = precision_recall_curve(s, m, n)
        fppi, miss = miss_rate_fppi_curve(s, m, n, self.n_images)
        return {"recall": recall, "precision": precision, "fppi": fppi, "miss_rate": miss}


class DetectionEvaluator:
    """Sorts, truncates and computes similarities once; then matches any criteria set.

    ``similarities`` maps a name to a :data:`Similarity` (built in: ``"ellipse"``
    ellipse IoU and ``"box"`` enclosing-box IoU); each is computed lazily, once
    per image. ``iou_floor``: the lowest IoU threshold that will be asked of the
    built-in ``"ellipse"`` similarity, which then skips the pairs that cannot
    reach it (:func:`ellipse_iou_matrix_above`); :meth:`match` refuses lower.
    """

    def __init__(self, images: Sequence[ImageDetections], max_dets: int = DEFAULT_MAX_DETS,
                 similarities: dict[str, Similarity] | None = None, iou_floor: float = 0.0):
        self.images = list(images)
        self.max_dets = int(max_dets)
        self.iou_floor = float(iou_floor)
        self.similarities = {"ellipse": lambda im: ellipse_similarity(im, self.iou_floor),
                             "box": ellipse_box_similarity}
        self._builtin = {"ellipse", "box"} - set(similarities or {})  # these see only the kept predictions
        self.similarities.update(similarities or {})
        self._prepared = [self._prepare(im) for im in self.images]
        self._kept: list[np.ndarray] = []

    def _prepare(self, im: ImageDetections) -> _Prepared:
        scores = np.asarray(im.pred_scores, float).reshape(-1)
        d = len(scores)
        g = len(np.asarray(im.gt_ellipses).reshape(-1, 5))
        cats = np.zeros(d, int) if im.pred_categories is None else np.asarray(im.pred_categories).reshape(-1)
        gcats = np.zeros(g, int) if im.gt_categories is None else np.asarray(im.gt_categories).reshape(-1)
        ig = np.zeros(g, bool) if im.gt_ignore is None else np.asarray(im.gt_ignore, bool).reshape(-1)
        order = np.argsort(-scores, kind="mergesort")
        # keep the max_dets best per category (pycocotools evaluates per image and category)
        sorted_cats = cats[order]
        rank = np.zeros(d, int)
        for c in np.unique(sorted_cats):
            sel = sorted_cats == c
            rank[sel] = np.arange(sel.sum())
        order = order[rank < self.max_dets]
        return _Prepared(scores=scores[order], categories=cats[order], gt_categories=gcats,
                         gt_ignore=ig, similarity={"order": order})

    def _similarity(self, i: int, name: str) -> np.ndarray:
        p = self._prepared[i]
        if name not in p.similarity:
            im = self.images[i]
            order = p.similarity["order"]
            d, g = len(np.asarray(im.pred_scores).reshape(-1)), len(p.gt_ignore)
            if len(order) == 0 or g == 0:
                p.similarity[name] = np.zeros((len(order), g))
            elif name in self._builtin:  # only the max_dets kept: 5,000 duplicates cost what 100 do
                kept = replace(im, pred_ellipses=np.asarray(im.pred_ellipses, float).reshape(-1, 5)[order],
                                           pred_scores=np.asarray(im.pred_scores, float).reshape(-1)[order],
                                           pred_categories=None if im.pred_categories is None
                                           else np.asarray(im.pred_categories).reshape(-1)[order])
                p.similarity[name] = np.asarray(self.similarities[name](kept), float).reshape(len(order), g)
            else:  # a caller's similarity may index its own per-prediction data: give it the whole image
                full = np.asarray(self.similarities[name](im), float)
                if full.shape != (d, g):
                    raise ValueError(f"similarity {name!r} returned shape {full.shape}, expected {(d, g)}")
                p.similarity[name] = full[order]
        return p.similarity[name]

    def _angle_error(self, i: int) -> np.ndarray:
        p = self._prepared[i]
        if p.angle_error is None:
            im = self.images[i]
            pe = np.asarray(im.pred_ellipses, float).reshape(-1, 5)[p.similarity["order"]]
            ge = np.asarray(im.gt_ellipses, float).reshape(-1, 5)
            p.angle_error = abs_angle_difference(pe[:, None, 4], ge[None, :, 4])
        return p.angle_error

    def match(self, criteria: Criteria, similarity: str = "ellipse") -> MatchResult:
        """Match every image under ``criteria`` (angle errors used only where finite)."""
        if similarity == "ellipse" and criteria.iou.size and criteria.iou.min() < self.iou_floor - 1e-12:
            raise ValueError(f"IoU threshold {criteria.iou.min()} is under this evaluator's floor {self.iou_floor}")
        use_angle = bool(np.any(np.isfinite(criteria.angle)))
        scores, cats, matched, ignored = [], [], [], []
        n_gt: dict = {}
        for i, p in enumerate(self._prepared):
            for c in np.unique(p.gt_categories[~p.gt_ignore]):
                n_gt[c] = n_gt.get(c, 0) + int(np.sum((p.gt_categories == c) & ~p.gt_ignore))
            for c in np.unique(p.categories):
                n_gt.setdefault(c, 0)
            if len(p.scores) == 0:
                continue
            allowed = p.categories[:, None] == p.gt_categories[None, :]
            m, ig = match_sorted_detections(self._similarity(i, similarity), criteria, p.gt_ignore,
                                            self._angle_error(i) if use_angle else None,
                                            None if allowed.all() else allowed)
            scores.append(p.scores)
            cats.append(p.categories)
            matched.append(m)
            ignored.append(ig)
        t = len(criteria.iou)
        return MatchResult(
            criteria=criteria,
            scores=np.concatenate(scores) if scores else np.zeros(0),
            categories=np.concatenate(cats) if cats else np.zeros(0, int),
            matched=np.concatenate(matched, axis=1) if matched else np.zeros((t, 0), bool),
            ignored=np.concatenate(ignored, axis=1) if ignored else np.zeros((t, 0), bool),
            n_gt=n_gt, n_images=len(self._prepared))


# --------------------------------------------------------------------------- the paper's metric set


def threshold_range(start: float, stop: float, step: float) -> np.ndarray:
    """``start`` to ``stop`` inclusive in steps of ``|step|`` (either direction), without float drift."""
    start, stop, step = float(start), float(stop), abs(float(step))
    if step == 0:
        if start != stop:
            raise ValueError("a zero step needs start == stop")
        return np.array([start])
    n = int(round(abs(stop - start) / step)) + 1
    if abs(abs(stop - start) - (n - 1) * step) > 1e-6 * max(step, 1.0):
        raise ValueError(f"{start}:{stop} is not a whole number of steps of {step}")
    return np.linspace(start, stop, n)


def iou_key(prefix: str, iou: float) -> str:
    """``"AP@0.75"``: IoU with two decimals."""
    return f"{prefix}@{iou:.2f}"


def angle_key(prefix: str, degrees: float) -> str:
    """``"APtheta@10"``: degrees as an integer where whole."""
    return f"{prefix}@{degrees:g}" if not float(degrees).is_integer() else f"{prefix}@{int(degrees)}"


def _percent(x: float):
    return None if not np.isfinite(x) else float(100.0 * x)


def _mean_percent(xs: np.ndarray):
    xs = np.asarray(xs, float)
    return None if xs.size == 0 or not np.all(np.isfinite(xs)) else float(100.0 * xs.mean())


def detection_metrics(images: Sequence[ImageDetections],
                      iou_thresholds: Sequence[float] = threshold_range(0.75, 0.95, 0.05),
                      angle_thresholds_deg: Sequence[float] = threshold_range(10, 2, 2),
                      default_iou: float | None = None,
                      mr_angle_thresholds_deg: Sequence[float] | None = None,
                      box_iou_thresholds: Sequence[float] | None = threshold_range(0.70, 0.90, 0.05),
                      coco_iou_thresholds: Sequence[float] | None = COCO_IOU_THRESHOLDS,
                      similarity: Similarity | None = None,
                      max_dets: int = DEFAULT_MAX_DETS) -> dict:
    """The paper's metric dict, in percent (``None`` where undefined).

    Keys, in order: ``AP_star``, ``AP@t`` (``t`` in ``iou_thresholds``),
    ``MR_star``, ``MR@t``, ``AP_theta_star``, ``APtheta@d`` (``d`` in
    ``angle_thresholds_deg``, at ``default_iou``, default the first IoU
    threshold), ``MR_theta_star``, ``MRtheta@d`` (``mr_angle_thresholds_deg``,
    default the AP angles); then extras: ``AP50:95`` (COCO AP over
    ``coco_iou_thresholds`` with the same similarity), ``MRbox_star`` and
    ``MRbox@t`` (MR over the IoU of the ellipses' enclosing boxes, the paper's
    appendix "MR over Bounding-Box IoU"). ``None`` for a threshold list skips it.
    ``similarity`` replaces ellipse IoU (not the box IoU of MRbox) as the match
    criterion, e.g. :func:`ellipse_mask_similarity`.
    """
    ious = np.asarray(iou_thresholds, float)
    angles = np.asarray(angle_thresholds_deg, float)
    mr_angles = angles if mr_angle_thresholds_deg is None else np.asarray(mr_angle_thresholds_deg, float)
    default = float(ious[0] if default_iou is None else default_iou)
    floor = min([ious.min(), default] + ([] if coco_iou_thresholds is None else [min(coco_iou_thresholds)]))
    extra = {} if similarity is None else {"custom": similarity}
    ev = DetectionEvaluator(images, max_dets, extra, iou_floor=floor)
    similarity = "ellipse" if similarity is None else "custom"
    out: dict = {}

    res = ev.match(Criteria.of(ious), similarity)
    ap, mr = res.ap(), res.mr()
    out["AP_star"] = _mean_percent(ap)
    out.update({iou_key("AP", t): _percent(v) for t, v in zip(ious, ap)})
    out["MR_star"] = _mean_percent(mr)
    out.update({iou_key("MR", t): _percent(v) for t, v in zip(ious, mr)})

    all_angles = np.unique(np.concatenate([angles, mr_angles]))
    res = ev.match(Criteria.of(default, np.deg2rad(all_angles)), similarity)
    ap_by = dict(zip(all_angles, res.ap()))
    mr_by = dict(zip(all_angles, res.mr()))
    out["AP_theta_star"] = _mean_percent([ap_by[a] for a in angles])
    out.update({angle_key("APtheta", a): _percent(ap_by[a]) for a in angles})
    out["MR_theta_star"] = _mean_percent([mr_by[a] for a in mr_angles])
    out.update({angle_key("MRtheta", a): _percent(mr_by[a]) for a in mr_angles})

    if coco_iou_thresholds is not None:
        coco = np.asarray(coco_iou_thresholds, float)
        out["AP50:95"] = _mean_percent(ev.match(Criteria.of(coco), similarity).ap())
    if box_iou_thresholds is not None:
        box = np.asarray(box_iou_thresholds, float)
        mr_box = ev.match(Criteria.of(box), "box").mr()
        out["MRbox_star"] = _mean_percent(mr_box)
        out.update({iou_key("MRbox", t): _percent(v) for t, v in zip(box, mr_box)})
    return out
