"""The second-stage refinement of final ellipses (beyond the paper).

The lean CPU model regresses the six offsets of Eq. 7 from f_e, which reads the U-Net's 3x3x32 latent
f_l, itself built on 16-channel reductions of the RoIs over Q (:class:`detector.heads.EllipseHead`).
As with the classifier (:mod:`detector.rescoring`), the RoIs carry more than that bottleneck passes.
:class:`detector.heads.EllipseRefinerHead` reads the same two RoIs of each final detection (after NMS)
and the detection's own ellipse in the frame of its square Q (:func:`ellipse_code`), and predicts a
correction (:func:`refine_ellipses`): a shift of the centre in units of Q_l, log factors of the two
semi-axes and a turn of the axes. Scores, visible boxes and 1-sigmas are not changed.

It is fitted on the frozen detector (``scripts/fit_rescorer.py --head refiner``) from the final
detections of its own training images (:func:`detector.rescoring.collect_samples`). A detection is a
sample when its ellipse's box overlaps a GT whole-object box at IoU >= :data:`MIN_SAMPLE_IOU`; its
target (:func:`refinement_targets`) is the GT centre's offset and the GT's extents along the
predicted axes (the support function ``sqrt(u^T M u)`` of its shape matrix M, so a circle's target
is its radius on both axes), and the turn to the GT's axes where the GT is elongated (``b/a`` at most
:data:`MAX_ROUND_RATIO`; a circle has no angle, and its turn is left out of the loss). Box-only
objects give no target. The loss is a smooth L1 of the normalised corrections, every set weighted
equally (:func:`fit_refiner`).
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from quadric_slam.detection_metrics import box_iou_matrix, paired_box_iou
from quadric_slam.ellipse import ellipse_bbox, ellipse_shape_matrix

from .ellipse_coder import normalize_ellipses
from .heads import EllipseRefinerHead
from .set_weights import set_row_weights

#: a detection whose ellipse box overlaps a GT ellipse's box at least this much is a fitting sample
MIN_SAMPLE_IOU = 0.4
#: the head's five outputs are the corrections divided by these: centre shift (dx, dy) / Q_l,
#: log a'/a, log b'/b and the turn theta' - theta (rad), so each output is of order one
CORRECTION_SCALES = (0.05, 0.05, 0.1, 0.1, 0.2)
#: corrections are clamped to this many scale units (an untrained or confused head cannot move an
#: ellipse far: at most 0.15 Q_l, a factor exp(0.3) and 0.6 rad)
MAX_CORRECTION = 3.0
#: a GT ellipse rounder than this (b/a) gives no angle target
MAX_ROUND_RATIO = 0.9


def ellipse_code(ellipses: Tensor, squares: Tensor) -> Tensor:
    """``(N, 6)``: ellipses ``(cx, cy, a, b, theta)`` (px, rad) in the frame of their squares
    ``(Q_x, Q_y, Q_l)``: ``(cx - Q_x) / Q_l``, ``(cy - Q_y) / Q_l``, ``log(2a / Q_l)``,
    ``log(2b / Q_l)``, ``cos 2 theta``, ``sin 2 theta``."""
    ql = squares[:, 2].clamp(min=1e-6)
    return torch.stack([(ellipses[:, 0] - squares[:, 0]) / ql, (ellipses[:, 1] - squares[:, 1]) / ql,
                        torch.log(2 * ellipses[:, 2].clamp(min=1e-6) / ql),
                        torch.log(2 * ellipses[:, 3].clamp(min=1e-6) / ql),
                        torch.cos(2 * ellipses[:, 4]), torch.sin(2 * ellipses[:, 4])], dim=1)


def refine_ellipses(ellipses: Tensor, squares: Tensor, outputs: Tensor, clamp: bool = True) -> Tensor:
    """The ellipses ``(N, 5)`` moved by the head's ``outputs`` ``(N, 5)`` (normalised corrections,
    clamped to +-:data:`MAX_CORRECTION` unless ``clamp`` is False): ``c += (o_x, o_y) * 0.05 Q_l``,
    ``a *= exp(0.1 o_a)``, ``b *= exp(0.1 o_b)``, ``theta += 0.2 o_theta``; normalised again (``a >= b``,
    theta wrapped)."""
    o = outputs.to(ellipses.dtype)
    if clamp:
        o = o.clamp(-MAX_CORRECTION, MAX_CORRECTION)
    k = torch.tensor(CORRECTION_SCALES, dtype=ellipses.dtype, device=ellipses.device)
    o = o * k
    ql = squares[:, 2]
    out = torch.stack([ellipses[:, 0] + o[:, 0] * ql, ellipses[:, 1] + o[:, 1] * ql,
                       ellipses[:, 2] * torch.exp(o[:, 2]), ellipses[:, 3] * torch.exp(o[:, 3]),
                       ellipses[:, 4] + o[:, 4]], dim=1)
    return normalize_ellipses(out)


def refinement_targets(pred: np.ndarray, squares: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """``(N, 5)`` normalised corrections that take each predicted ellipse ``pred`` (N, 5) in its
    square ``squares`` (N, 3) to its GT ellipse ``gt`` (N, 5): the centre offset over Q_l, the log
    ratios of the GT's extents along the predicted major and minor axes to the predicted semi-axes,
    and the turn of the predicted axes onto the GT's (in ``[-pi/2, pi/2)``; NaN for a GT with ``b/a >``
    :data:`MAX_ROUND_RATIO`), each divided by :data:`CORRECTION_SCALES` (not clamped)."""
    pred, squares, gt = (np.asarray(v, float).reshape(-1, k) for v, k in ((pred, 5), (squares, 3), (gt, 5)))
    m = ellipse_shape_matrix(gt)
    c, s = np.cos(pred[:, 4]), np.sin(pred[:, 4])
    u = np.stack([c, s], axis=1)
    v = np.stack([-s, c], axis=1)
    h_u = np.sqrt(np.einsum("ni,nij,nj->n", u, m, u))
    h_v = np.sqrt(np.einsum("ni,nij,nj->n", v, m, v))
    ql = squares[:, 2]
    turn = np.mod(gt[:, 4] - pred[:, 4] + np.pi / 2, np.pi) - np.pi / 2
    turn = np.where(gt[:, 3] <= MAX_ROUND_RATIO * gt[:, 2], turn, np.nan)
    t = np.stack([(gt[:, 0] - pred[:, 0]) / ql, (gt[:, 1] - pred[:, 1]) / ql,
                  np.log(h_u / pred[:, 2]), np.log(h_v / pred[:, 3]), turn], axis=1)
    return t / np.asarray(CORRECTION_SCALES)


def select_refinement_targets(pred_ellipses: np.ndarray, squares: np.ndarray,
                              gt_ellipses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Targets ``(D, 5)`` of :func:`refinement_targets` for each detection against the GT ellipse
    whose box it overlaps most, and that GT's mean radius ``sqrt(a b)`` over the detection's Q_l
    ``(D,)``; NaN where that
    IoU is under :data:`MIN_SAMPLE_IOU` or no GT has an ellipse (box-only GT rows of ``gt_ellipses``
    are NaN)."""
    d = len(pred_ellipses)
    out, radii = np.full((d, 5), np.nan), np.full(d, np.nan)
    best = best_gt_ellipse(pred_ellipses, gt_ellipses)
    ok = best >= 0
    if ok.any():
        gt = np.asarray(gt_ellipses, float)[best[ok]]
        out[ok] = refinement_targets(pred_ellipses[ok], squares[ok], gt)
        radii[ok] = np.sqrt(gt[:, 2] * gt[:, 3]) / squares[ok, 2]
    return out, radii


def best_gt_ellipse(pred_ellipses: np.ndarray, gt_ellipses: np.ndarray, min_iou: float = MIN_SAMPLE_IOU) -> np.ndarray:
    """``(D,)`` int: for each predicted ellipse the row of ``gt_ellipses`` whose box it overlaps most
    (IoU of the ellipses' boxes), or -1 where that IoU is under ``min_iou`` or no GT row has an
    ellipse (box-only rows are NaN)."""
    d = len(pred_ellipses)
    out = np.full(d, -1, int)
    gt = np.asarray(gt_ellipses, float).reshape(-1, 5)
    known = np.flatnonzero(np.isfinite(gt).all(axis=1))
    if d == 0 or not len(known):
        return out
    iou = box_iou_matrix(ellipse_bbox(np.asarray(pred_ellipses, float)), ellipse_bbox(gt[known]))
    best = iou.argmax(axis=1)
    ok = iou[np.arange(d), best] >= min_iou
    out[ok] = known[best[ok]]
    return out


def code_ellipses(codes: Tensor) -> Tensor:
    """``(N, 5)``: the ellipses of :func:`ellipse_code` codes in the frame of their square (centre at
    the origin, side 1)."""
    return torch.stack([codes[:, 0], codes[:, 1], 0.5 * codes[:, 2].exp(), 0.5 * codes[:, 3].exp(),
                        0.5 * torch.atan2(codes[:, 5], codes[:, 4])], dim=1)


def target_ellipses(codes: Tensor, targets: Tensor) -> Tensor:
    """``(N, 5)``: what each target asks for, in the frame of the square: the code's ellipse moved by its
    target (:func:`refine_ellipses` of the unclamped target; no turn where the target has none)."""
    pred = code_ellipses(codes)
    unit = pred.new_tensor([[0.0, 0.0, 1.0]]).expand(len(pred), 3)
    return refine_ellipses(pred, unit, torch.nan_to_num(targets.to(pred.dtype), nan=0.0), clamp=False)


def sample_box_iou(codes: Tensor, targets: Tensor) -> np.ndarray:
    """``(N,)``: IoU of the bounding boxes of each sample's ellipse and of its target ellipse
    (:func:`target_ellipses`): how good the detection already is."""
    return paired_box_iou(ellipse_bbox(code_ellipses(codes).double().numpy()),
                          ellipse_bbox(target_ellipses(codes, targets).double().numpy()))


def fit_refiner(head: EllipseRefinerHead, sets: list[tuple[Tensor, Tensor, Tensor]], epochs: int = 4,
                lr: float = 1e-3, batch_size: int = 256, weight_decay: float = 1e-3, seed: int = 0) -> list[float]:
    """Fit ``head`` (in place) on ``sets`` of ``(inputs (N, 2C, 7, 7), codes (N, 6), targets (N, 5))``
    (rows with targets only; a NaN turn is left out) by a smooth L1 of its outputs against the
    targets, every set carrying the same total weight, AdamW. Returns the mean loss of each epoch."""
    gen = torch.Generator().manual_seed(seed)
    x = torch.cat([s[0] for s in sets])
    code = torch.cat([s[1] for s in sets]).float()
    t = torch.cat([s[2] for s in sets]).float()
    known = torch.isfinite(t)
    t = torch.where(known, t, torch.zeros_like(t)).clamp(-3 * MAX_CORRECTION, 3 * MAX_CORRECTION)
    n = len(t)
    w = set_row_weights([len(s[2]) for s in sets])
    opt = torch.optim.AdamW(head.parameters(), lr=lr, weight_decay=weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, epochs * ((n + batch_size - 1) // batch_size)))
    history = []
    for _ in range(epochs):
        head.train()
        perm = torch.randperm(n, generator=gen)
        total = 0.0
        for i in range(0, n, batch_size):
            idx = perm[i:i + batch_size]
            if len(idx) < 2:  # BatchNorm needs two rows
                continue
            per_row = (F.smooth_l1_loss(head(x[idx].float(), code[idx]), t[idx], reduction="none")
                       * known[idx]).sum(1)
            loss = (per_row * w[idx]).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            total += float(loss.detach()) * len(idx)
        history.append(total / n)
    head.eval()
    return history
