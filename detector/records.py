"""The one conversion of a prediction (``EllipseDetector.predict``'s per-image dict) into records.

A prediction holds ``ellipses`` (N, 5) whole-object ellipses ``(cx, cy, a, b, theta)`` in pixels of the
input image, ``scores`` (N,), ``visible_boxes`` (N, 4) ``[x0, y0, x1, y1]`` of the visible part, and
``sigmas`` (N, 5) 1-sigma uncertainties or None (DESIGN.md, "Data between layers"). Everything that
writes detections goes through here:

* :func:`prediction_to_detections`: :class:`~quadric_slam.scene_io.Detection` records, for
  ``detections.json`` and the fusion;
* :func:`prediction_to_coco`: COCO results rows (``image_id``, ``category_id``, visible ``bbox``
  ``[x, y, w, h]``, ``score``, ``ellipse``, ``sigma``), for the metric commands.
"""
from __future__ import annotations

import numpy as np

from quadric_slam.scene_io import Detection


def prediction_to_detections(pred: dict) -> list[Detection]:
    """One image's prediction as :class:`Detection` records, in the prediction's (score) order."""
    sig = pred.get("sigmas")
    return [Detection(ellipse=np.asarray(pred["ellipses"][k], float), score=float(pred["scores"][k]),
                      visible_box=np.asarray(pred["visible_boxes"][k], float),
                      sigma=None if sig is None else np.asarray(sig[k], float))
            for k in range(len(pred["scores"]))]


def prediction_to_coco(pred: dict, image_id, category_id=1) -> list[dict]:
    """One image's prediction as COCO results rows (``sigma`` only when the model predicts it)."""
    sig = pred.get("sigmas")
    rows = []
    for k in range(len(pred["scores"])):
        x0, y0, x1, y1 = (float(v) for v in pred["visible_boxes"][k])
        row = {"image_id": image_id, "category_id": category_id, "bbox": [x0, y0, x1 - x0, y1 - y0],
               "score": float(pred["scores"][k]), "ellipse": [float(v) for v in pred["ellipses"][k]]}
        if sig is not None:
            row["sigma"] = [float(v) for v in sig[k]]
        rows.append(row)
    return rows
