"""The second-stage re-scorer of final detections (beyond the paper).

Ellipse R-CNN's classifier (Sec. IV-E) reads ``[f_c, f_e]``, and in the lean CPU model f_c passes a
16-channel bottleneck. On the real photos its ranking is what limits the F1: on the ACFR apples
most missed fruit *are* detected, with a score under the threshold, and most false detections
overlap no fruit. A wider classifier fitted on the frozen detector's region features of its own
final detections ranks them better (measured on the ACFR validation photos at native scale, after
a fit on the training photos only: detection AP50 79.6 -> 83.3, the best F1 77.9 -> 81.8).

:class:`detector.heads.RescoringHead` is that classifier. It reads the two RoIs of the ellipse stage
of each final detection (after NMS) and adds a correction ``delta`` to the classifier's calibrated
logit, so the score becomes ``sigmoid(z - shift + delta)``. It is fitted on the frozen detector
(:func:`fit_rescorer`, ``scripts/fit_rescorer.py``): every training image at the scale that brings
its set's median object to ``fruit_px`` (times a jitter), its final detections labelled as the
evaluation does (IoU >= 0.5 of the predicted ellipse's box with a GT whole-object box, or for
box-only annotations of the predicted visible box with the GT visible box, one-to-one, greedy by
score: duplicates are negatives), and a binary cross-entropy of the corrected score, each set
weighted equally. NMS and the ``score_thresh`` cut still use the classifier's own score.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from quadric_slam.detection_metrics import Criteria, box_iou_matrix, match_sorted_detections
from quadric_slam.ellipse import ellipse_bbox

from .augment import resize_affine, transform_box_corners, transform_known_ellipses
from .dataset import ImageRecord, image_to_tensor
from .ellipse_refinement import ellipse_code, select_refinement_targets
from .heads import RescoringHead
from .image_io import read_image_rgb
from .mixed_data import object_diameters
from .set_weights import set_row_weights

#: the match criterion of the labels: box IoU at least this (the real-photo F1's)
MATCH_IOU = 0.5


@dataclass
class RescoringSamples:
    """Final detections of a frozen detector with what the second-stage heads (the re-scorer and the
    refiner, :mod:`detector.ellipse_refinement`) need to learn from them."""

    inputs: torch.Tensor  # (N, 2C, 7, 7) float16: RescoringHead.inputs of each detection
    base_logits: torch.Tensor  # (N,) float32: the classifier's calibrated logit z - shift
    labels: torch.Tensor  # (N,) bool: a true positive under the evaluation's matching
    n_gt: int  # objects in the images (the recall's denominator)
    codes: torch.Tensor | None = None  # (N, 6) float32: the ellipse in its square Q (ellipse_code)
    targets: torch.Tensor | None = None  # (N, 5) float32: refinement targets, NaN rows: none
    gt_radii: torch.Tensor | None = None  # (N,) float32: sqrt(a b) of the target's GT over Q_l, NaN: none


def label_detections(scores: np.ndarray, pred_ellipses: np.ndarray, pred_boxes: np.ndarray,
                     gt_ellipses: np.ndarray, gt_boxes: np.ndarray) -> np.ndarray:
    """``(D,)`` bool: which detections match a GT object one-to-one (greedy by score) at box IoU >=
    :data:`MATCH_IOU`. A GT with a whole ellipse is compared with the predicted ellipse's box; a
    box-only GT (NaN ellipse) with the predicted visible box."""
    d, g = len(scores), len(gt_boxes)
    if d == 0 or g == 0:
        return np.zeros(d, bool)
    known = np.isfinite(gt_ellipses).all(axis=1)
    gt_ell_boxes = ellipse_bbox(np.where(known[:, None], gt_ellipses, 1.0))
    sim = np.where(known[None, :], box_iou_matrix(ellipse_bbox(pred_ellipses), gt_ell_boxes),
                   box_iou_matrix(pred_boxes, gt_boxes))
    order = np.argsort(-scores, kind="stable")
    matched, _ = match_sorted_detections(sim[order], Criteria.of(MATCH_IOU))
    out = np.zeros(d, bool)
    out[order] = matched[0]
    return out


@torch.no_grad()
def detections_with_inputs(model: torch.nn.Module, image: np.ndarray) -> dict[str, torch.Tensor]:
    """The final detections of ``model`` (eval mode, image_size 0) on one RGB uint8 image at its own
    pixels, with their re-scorer inputs and base logits (``rescoring_inputs``, ``base_logits``)."""
    heads = model.roi_heads
    heads.record_rescoring_inputs = True
    try:
        return model([image_to_tensor(image)])[0]
    finally:
        heads.record_rescoring_inputs = False


def collect_samples(model: torch.nn.Module, records: list[ImageRecord], fruit_px: float,
                    jitters: tuple[float, ...] = (1.0,), rng: np.random.Generator | None = None) -> RescoringSamples:
    """Run the frozen ``model`` on every record at ``fruit_px / median object diameter`` of the set
    times each of ``jitters`` (a jitter 0 draws one log-uniformly from [0.7, 1.4] with ``rng``) and
    label its final detections (:func:`label_detections`) and give each its refinement target, if any
    (:func:`detector.ellipse_refinement.select_refinement_targets`)."""
    rng = rng or np.random.default_rng(0)
    diam = [object_diameters(r.boxes, r.ellipses) for r in records if len(r.boxes)]
    set_median = float(np.median(np.concatenate(diam))) if diam else fruit_px
    xs, zs, labels, codes, targets, radii, n_gt = [], [], [], [], [], [], 0
    for rec in records:
        image = read_image_rgb(rec.path)
        h, w = image.shape[:2]
        d = object_diameters(rec.boxes, rec.ellipses) if len(rec.boxes) else np.zeros(0)
        base = fruit_px / (float(np.median(d)) if len(d) else set_median)
        for j in jitters:
            s = base * (j if j > 0 else math.exp(rng.uniform(math.log(0.7), math.log(1.4))))
            size = (max(16, int(round(w * s))), max(16, int(round(h * s))))
            scaled = cv2.resize(image, size, interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
            det = detections_with_inputs(model, scaled)
            to_scaled = resize_affine(w, h, *size)  # cv2.resize's map, pixel centres at integers
            gt_e = transform_known_ellipses(rec.ellipses, to_scaled)
            gt_b = transform_box_corners(rec.boxes, to_scaled)
            lab = label_detections(det["scores"].float().numpy(), det["ellipses"].float().numpy(),
                                   det["boxes"].float().numpy(), gt_e, gt_b)
            ell, squares = det["ellipses"].float(), det["squares"].float()
            tgt, rad = select_refinement_targets(ell.numpy(), squares.numpy(), gt_e)
            xs.append(det["rescoring_inputs"].half())
            zs.append(det["base_logits"].float())
            labels.append(torch.from_numpy(lab))
            codes.append(ellipse_code(ell, squares))
            targets.append(torch.from_numpy(tgt).float())
            radii.append(torch.from_numpy(rad).float())
            n_gt += len(rec.boxes)
    return RescoringSamples(torch.cat(xs), torch.cat(zs), torch.cat(labels), n_gt, torch.cat(codes),
                            torch.cat(targets), torch.cat(radii))


def fit_rescorer(head: RescoringHead, sets: list[RescoringSamples], epochs: int = 3, lr: float = 1e-3,
                 batch_size: int = 256, weight_decay: float = 1e-3, seed: int = 0,
                 set_weights: list[float] | None = None) -> list[float]:
    """Fit ``head`` (in place) by binary cross-entropy of ``sigmoid(base_logit + delta)`` against the
    labels, each set carrying a total weight in proportion to ``set_weights`` (default: the same),
    AdamW, horizontal flips of the feature maps (an image flip, to first order). Returns the mean
    loss of each epoch."""
    w = set_row_weights([len(s.labels) for s in sets], set_weights)
    gen = torch.Generator().manual_seed(seed)
    x = torch.cat([s.inputs for s in sets])
    z = torch.cat([s.base_logits for s in sets])
    y = torch.cat([s.labels for s in sets]).float()
    opt = torch.optim.AdamW(head.parameters(), lr=lr, weight_decay=weight_decay)
    history = []
    for _ in range(epochs):
        head.train()
        perm = torch.randperm(len(y), generator=gen)
        total = 0.0
        for i in range(0, len(y), batch_size):
            idx = perm[i:i + batch_size]
            if len(idx) < 2:  # BatchNorm needs two rows
                continue
            xb = x[idx].float()
            if torch.rand(1, generator=gen).item() < 0.5:
                xb = xb.flip(-1)
            loss = F.binary_cross_entropy_with_logits(z[idx] + head(xb), y[idx], weight=w[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        history.append(total / len(y))
    head.eval()
    return history
