"""Losses of the ellipse stage (Eq. 9-11 and the training objective, Sec. IV-D).

All are normalised like torchvision's ``fastrcnn_loss``: summed over the positive RoIs and divided
by the number N of sampled RoIs (the paper's ``1/N sum_i p*_i (...)``), except L_occl, the
average binary cross-entropy over the cells of the positive RoIs.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from .angle_vector import doubled_angle_vectors, elongation
from .ellipse_coder import angle_residual

# smooth-L1 transition, the same as torchvision's box-regression loss
SMOOTH_L1_BETA = 1.0 / 9.0


def ellipse_offset_residuals(pred: Tensor, target: Tensor, rectify: bool = True) -> Tensor:
    """``delta - delta*`` per offset ``(P, K)``; the last (``delta_Theta``) is ``rho / pi`` (Eq. 10),
    or the plain difference when ``rectify`` is False (Fig. 7's strategies without rectification)."""
    if not rectify:
        return pred - target
    return torch.cat([pred[:, :-1] - target[:, :-1], angle_residual(pred[:, -1:], target[:, -1:])], dim=1)


def ellipse_regression_loss(pred: Tensor, target: Tensor, num_sampled: int, rectify: bool = True,
                            term_mask: Tensor | None = None) -> Tensor:
    """L_e (Eq. 9): smooth L1 on the offset residuals of the positives, ``/ num_sampled``.

    ``term_mask`` (P, K) bool keeps only the terms whose target is defined (the angle of a circle
    is not); masked terms contribute exactly zero, gradient included.
    """
    r = ellipse_offset_residuals(pred, target, rectify)
    per_term = F.smooth_l1_loss(r, torch.zeros_like(r), beta=SMOOTH_L1_BETA, reduction="none")
    if term_mask is not None:
        per_term = torch.where(term_mask, per_term, torch.zeros_like(per_term))
    return per_term.sum() / max(num_sampled, 1)


def laplace_nll_loss(residuals: Tensor, scales: Tensor, num_sampled: int, term_mask: Tensor | None = None) -> Tensor:
    """Laplace negative log-likelihood ``|d| / b + log b`` per offset (beyond the paper).

    The residuals are detached: this loss trains only the scales ``b``; the offsets keep the
    paper's smooth-L1 objective. ``term_mask`` as in :func:`ellipse_regression_loss`.
    """
    nll = residuals.detach().abs() / scales + torch.log(scales)
    if term_mask is not None:
        nll = torch.where(term_mask, nll, torch.zeros_like(nll))
    return nll.sum() / max(num_sampled, 1)


def occlusion_loss(mask_logits: Tensor, mask_targets: Tensor) -> Tensor:
    """L_occl: average binary cross-entropy over the cells of the positive RoIs (0 when none)."""
    if mask_logits.numel() == 0:
        return mask_logits.sum() * 0.0
    return F.binary_cross_entropy_with_logits(mask_logits, mask_targets)


def angle_vector_loss(pred: Tensor, gt_ellipses: Tensor, angle_known: Tensor, num_sampled: int) -> Tensor:
    """The doubled-angle readout's loss (beyond the paper, :mod:`detector.angle_vector`):
    ``sum_i epsilon_i ||v_i - v*_i||^2 / N`` over the positives ``(P, 2)`` whose angle is defined
    (``angle_known`` (P,) bool), ``epsilon = (a - b) / (a + b)`` of the GT ellipse, normalised like L_e
    by the number N of sampled RoIs."""
    w = torch.where(angle_known, elongation(gt_ellipses).clamp(min=0.0), torch.zeros_like(gt_ellipses[:, 0]))
    err = (pred - doubled_angle_vectors(gt_ellipses[:, 4])).pow(2).sum(dim=1)
    return (w * err).sum() / max(num_sampled, 1)
