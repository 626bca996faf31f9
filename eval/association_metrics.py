"""Association quality of a multi-view result at the detection level (scripts/eval_fusion.py, scripts/eval_3d.py).

``truth[image]`` gives each detection's ground-truth object index (-1: a false detection). Each track (an
object's detections, or a track the pipeline formed but could not localize) is labelled with the object most
of its detections belong to; a detection in a track is correct when it belongs to that object and the track is
the largest one with that label. Precision = correct / detections placed in tracks; recall = correct /
detections of objects detected in at least two views.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from quadric_slam.ellipsoid import Ellipsoid, project_ellipsoids
from quadric_slam.iou import ellipse_iou_matrix


def association_precision_recall(result, truth: Mapping[str, np.ndarray]) -> tuple[int, int, int]:
    """``(correct, placed, associable)`` detection counts of a ``LocalizationResult`` (module docstring)."""
    tracks = [labels for _, labels in object_track_labels(result, truth)]
    # tracks the pipeline formed but did not report (too few views, failed or implausible fits) were still associated
    tracks += [[truth[n][k] for n, k in u.detections] for u in result.unlocalized
               if not u.reason.startswith("no consistent")]
    best: dict[int, int] = {}
    labelled = []
    for labels in tracks:
        lab, n = _majority(labels)
        labelled.append((lab, n, len(labels)))
        if lab >= 0:
            best[lab] = max(best.get(lab, 0), n)
    correct, placed, claimed = 0, 0, set()
    for lab, n, size in labelled:
        placed += size
        if lab >= 0 and n == best[lab] and lab not in claimed:
            correct += n
            claimed.add(lab)
    counts: dict[int, int] = {}
    for t in truth.values():
        for k in t[t >= 0]:
            counts[int(k)] = counts.get(int(k), 0) + 1
    associable = sum(c for c in counts.values() if c >= 2)
    return correct, placed, associable


def object_track_labels(result, truth: Mapping[str, np.ndarray]) -> list[tuple[int, list[int]]]:
    """Per localized object of a ``LocalizationResult`` (``result.objects`` order): ``(object id, the GT index
    of each of its detections)``, -1 for a detection that matches no GT object (``truth`` as
    :func:`label_detections` gives it)."""
    return [(int(o.id), [int(truth[v][k]) for v, k in o.detections]) for o in result.objects]


def _majority(labels) -> tuple[int, int]:
    """``(label, count)`` of the GT object most of a track's detection labels name (ties: the lowest index);
    ``(-1, 0)`` when none names one."""
    labels = np.asarray(labels, np.int64)
    real = labels[labels >= 0]
    if not len(real):
        return -1, 0
    lab = int(np.bincount(real).argmax())
    return lab, int((labels == lab).sum())


def label_detections(cameras: Mapping, ellipses: Mapping[str, np.ndarray], gt: Sequence[Ellipsoid],
                     listed: Mapping[str, Sequence[int]] | None = None, min_iou: float = 0.5) -> dict[str, np.ndarray]:
    """Each detection's GT index by one-to-one greedy matching (highest ellipse IoU first, at least
    ``min_iou``) to the exact projections ``C* = P Q* P^T`` of the GT objects (only those ``listed`` in
    the view when given); -1 for a detection that matches none."""
    truth = {}
    for name, cam in cameras.items():
        det = np.asarray(ellipses.get(name, np.zeros((0, 5))), float).reshape(-1, 5)
        idx = np.asarray(list(range(len(gt))) if listed is None else list(listed.get(name, ())), int)
        labels = -np.ones(len(det), np.int64)
        if len(det) and len(idx):
            proj = project_ellipsoids([gt[i] for i in idx], cam)
            iou = ellipse_iou_matrix(det, proj)
            order = np.dstack(np.unravel_index(np.argsort(-iou, axis=None), iou.shape))[0]
            used_d, used_g = set(), set()
            for d, g in order:
                if iou[d, g] < min_iou:
                    break
                if d in used_d or g in used_g:
                    continue
                labels[d] = idx[g]
                used_d.add(d)
                used_g.add(g)
        truth[name] = labels
    return truth
