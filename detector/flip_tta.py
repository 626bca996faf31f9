"""Horizontal-flip test-time augmentation: the detections of an image and of its mirror image, fused.

The model sees each image twice, as it is and mirrored (``u' = W - 1 - u``, :func:`detector.augment.hflip_affine`),
at the same working scale. :func:`mirror_detections` maps the mirrored pass's detections back to the
image. :func:`fuse_flip_pair` then pairs the two sets one-to-one by the IoU of the ellipses' boxes
(an optimal assignment, IoU >= ``FUSE_IOU``). A pair becomes one detection: the mean centre, the mean
shape matrix ``M = R diag(a^2, b^2) R^T`` (so the angle is averaged as a doubled angle, weighted by
elongation, and a / b never swap), the mean visible box and 1-sigmas, and the mean score. A detection
seen in one pass only keeps its geometry at half its score, the mean with the pass that missed it.
That is the usual rule of ensembles (weighted boxes fusion): at the default threshold 0.5, a
detection survives alone only if the model was sure of it.

Twice the detector's time. ``EllipseDetector.predict(..., flip=True)``; ``--flip-tta`` on
``python -m detector detect`` and ``python -m eval real-photos``; on by default in ``localize``
(``fusion.localize.DEFAULT_FLIP_TTA``, ``--no-flip-tta`` for one pass).
"""
from __future__ import annotations

import numpy as np

from quadric_slam.detection_metrics import box_iou_matrix
from quadric_slam.ellipse import ellipse_bbox, mean_ellipse_pairs

from .augment import hflip_affine, transform_box_corners, transform_ellipses

#: the ``--flip-tta`` option's help, one text for every command that has it
CLI_HELP = ("horizontal-flip test-time augmentation: detect each image also mirrored and fuse the two passes "
            "(better angles and ranking, twice the detector's time)")
#: two detections of the two passes are the same object when their ellipses' boxes overlap this much
FUSE_IOU = 0.55
#: the score of a detection seen in one pass only, as a fraction of its own
UNPAIRED_SCORE = 0.5


def mirror_detections(d: dict, width: int) -> dict:
    """A prediction dict of the mirrored image (``ellipses``, ``scores``, ``visible_boxes``,
    ``sigmas`` or None, in pixels of the mirrored image) in pixels of the image itself."""
    a = hflip_affine(width)
    # a reflection keeps the scores and every 1-sigma as they are
    return {**d, "ellipses": transform_ellipses(d["ellipses"], a),
            "visible_boxes": transform_box_corners(d["visible_boxes"], a)}


def fuse_flip_pair(d: dict, m: dict, iou: float = FUSE_IOU) -> dict:
    """One detection per object from the image's pass ``d`` and the mirrored pass ``m`` (already in
    the image's pixels, :func:`mirror_detections`); the same keys, highest score first."""
    e1, e2 = np.asarray(d["ellipses"], float).reshape(-1, 5), np.asarray(m["ellipses"], float).reshape(-1, 5)
    s1, s2 = np.asarray(d["scores"], float), np.asarray(m["scores"], float)
    pairs = np.zeros((0, 2), int)
    if len(e1) and len(e2):
        from scipy.optimize import linear_sum_assignment

        sim = box_iou_matrix(ellipse_bbox(e1), ellipse_bbox(e2))
        rows, cols = linear_sum_assignment(-sim)
        ok = sim[rows, cols] >= iou
        pairs = np.stack([rows[ok], cols[ok]], axis=1)
    i, j = pairs[:, 0], pairs[:, 1]
    only1 = np.setdiff1d(np.arange(len(e1)), i)
    only2 = np.setdiff1d(np.arange(len(e2)), j)

    def joined(a: np.ndarray, b: np.ndarray, paired: np.ndarray | None = None) -> np.ndarray:
        """The pairs (their mean unless ``paired`` is given), then the lone rows of each pass."""
        return np.concatenate([0.5 * (a[i] + b[j]) if paired is None else paired, a[only1], b[only2]])

    fused = mean_ellipse_pairs(e1[i], e2[j])
    scores = joined(UNPAIRED_SCORE * s1, UNPAIRED_SCORE * s2, paired=0.5 * (s1[i] + s2[j]))
    boxes = [np.asarray(x["visible_boxes"], float).reshape(-1, 4) for x in (d, m)]
    out = {"ellipses": joined(e1, e2, paired=fused), "scores": scores, "visible_boxes": joined(*boxes),
           "sigmas": None}
    if d.get("sigmas") is not None and m.get("sigmas") is not None:
        out["sigmas"] = joined(*[np.asarray(x["sigmas"], float).reshape(-1, 5) for x in (d, m)])
    order = np.argsort(-scores, kind="stable")
    return {k: (None if v is None else v[order]) for k, v in out.items()}
