"""Ellipse offsets of Ellipse R-CNN (Sec. IV-B): encoding (Eq. 6 / Eq. 7), decoding (Eq. 8),
the rectified angle difference rho (Eq. 10) and the Laplace-sigma propagation.

Conventions (DESIGN.md): ellipses ``(cx, cy, a, b, theta)`` in image pixels, ``a >= b > 0``,
``theta`` in ``(-pi/2, pi/2]`` radians. A square region ``Q`` is ``(Q_x, Q_y, Q_l)``: centre and
side in pixels; around a box ``(x0, y0, x1, y1)`` it shares the box centre and has
``Q_l = sqrt(w^2 + h^2)``.

Eq. 7 (``use_scale=True``, six offsets, the default)::

    delta_x = s (E_x - Q_x) / Q_l        delta_y = s (E_y - Q_y) / Q_l
    delta_a = log(2 s E_a / Q_l)         delta_b = log(2 s E_b / Q_l)
    delta_s = log((s + 1) / 2)           delta_Theta = E_Theta / pi

with the visibility ratio ``s = Q_l / E_l``, ``E_l = 2 sqrt(E_a^2 + E_b^2)`` (the side of the
square enclosing the whole GT ellipse, i.e. the diagonal of its bounding box, the paper's text
after Eq. 7 and the Fig. 6 caption). ``s`` is in ``(0, 1]`` whenever ``Q`` comes from a box
inside the ellipse's bounding box; for a loose proposal it may exceed 1, which Eq. 7 allows.
Then ``Q_l / s = E_l`` and the offsets are those of Eq. 6 taken against a square of side
``E_l``: ``delta_x = (E_x - Q_x) / E_l`` is bounded by the ellipse's own size however small the
visible part, and ``delta_a = log(E_a / sqrt(E_a^2 + E_b^2))`` lies in ``[-log(sqrt 2), 0)``
(``delta_b`` depends only on the axis ratio). Eq. 6 (``use_scale=False``, five offsets) drops ``s`` and
diverges as ``Q_l -> 0``.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

HALF_PI = math.pi / 2
# Upper clamp on the log-size offsets and lower clamp on s' when decoding predictions, so an
# untrained network cannot produce infinite ellipses (same role as torchvision's bbox_xform_clip).
LOG_SIZE_CLIP = math.log(1000.0 / 16)
MIN_SCALE = 1e-3


def wrap_half_pi(theta: Tensor) -> Tensor:
    """Wrap angles (radians) into ``(-pi/2, pi/2]``."""
    return HALF_PI - torch.remainder(HALF_PI - theta, math.pi)


def rectify_angle(theta: Tensor) -> Tensor:
    """The rectification of Eq. 8 / Eq. 10: ``atan2(sin, cos)`` if ``cos >= 0`` else ``atan2(-sin, -cos)``.

    Maps any angle to the equivalent axis angle (modulo pi) in ``[-pi/2, pi/2]``.
    """
    s, c = torch.sin(theta), torch.cos(theta)
    flip = c < 0
    return torch.atan2(torch.where(flip, -s, s), torch.where(flip, -c, c))


def angle_residual(pred_delta_theta: Tensor, target_delta_theta: Tensor) -> Tensor:
    """``rho(delta_Theta, delta*_Theta) / pi`` of Eq. 9-10: the offset residual modulo 1 (pi in angle).

    ``varphi = pi (delta - delta*)`` is rectified into ``[-pi/2, pi/2]`` so that axes at ``+pi/2``
    and ``-pi/2`` differ by zero, not pi. Returned in offset units (divided by pi).
    """
    return rectify_angle(math.pi * (pred_delta_theta - target_delta_theta)) / math.pi


def normalize_ellipses(e: Tensor) -> Tensor:
    """Ellipses with ``a >= b`` (swapping axes and rotating by pi/2) and ``theta`` in ``(-pi/2, pi/2]``."""
    swap = e[..., 2] < e[..., 3]
    a = torch.where(swap, e[..., 3], e[..., 2])
    b = torch.where(swap, e[..., 2], e[..., 3])
    theta = wrap_half_pi(e[..., 4] + swap.to(e.dtype) * HALF_PI)
    return torch.stack([e[..., 0], e[..., 1], a, b, theta], dim=-1)


def boxes_to_squares(boxes: Tensor) -> Tensor:
    """Extended squares ``(Q_x, Q_y, Q_l)`` of boxes ``(x0, y0, x1, y1)``: same centre, ``Q_l = sqrt(w^2 + h^2)``."""
    w = boxes[..., 2] - boxes[..., 0]
    h = boxes[..., 3] - boxes[..., 1]
    cx = 0.5 * (boxes[..., 0] + boxes[..., 2])
    cy = 0.5 * (boxes[..., 1] + boxes[..., 3])
    return torch.stack([cx, cy, torch.sqrt(w * w + h * h)], dim=-1)


def squares_to_boxes(squares: Tensor) -> Tensor:
    """``(Q_x, Q_y, Q_l)`` -> the square as a box ``(x0, y0, x1, y1)`` in pixels."""
    half = 0.5 * squares[..., 2]
    return torch.stack([squares[..., 0] - half, squares[..., 1] - half,
                        squares[..., 0] + half, squares[..., 1] + half], dim=-1)


def ellipse_square_side(ellipses: Tensor) -> Tensor:
    """``E_l = 2 sqrt(a^2 + b^2)``: side of the square enclosing the ellipse's bounding box (any theta)."""
    return 2.0 * torch.sqrt(ellipses[..., 2] ** 2 + ellipses[..., 3] ** 2)


def visibility_scale(squares: Tensor, ellipses: Tensor) -> Tensor:
    """The visibility ratio ``s = Q_l / E_l`` of Eq. 7 (ground truth)."""
    return squares[..., 2] / ellipse_square_side(ellipses)


def encode_ellipses(ellipses: Tensor, squares: Tensor, use_scale: bool = True) -> Tensor:
    """Regression targets delta* of ellipses w.r.t. squares Q.

    ``use_scale=True``: Eq. 7, returns ``(..., 6)`` = ``(delta_x, delta_y, delta_a, delta_b,
    delta_s, delta_Theta)``. ``use_scale=False``: Eq. 6, returns ``(..., 5)`` without ``delta_s``.
    """
    offsets = _encode(ellipses, squares, visibility_scale(squares, ellipses) if use_scale else None)
    return offsets if use_scale else torch.cat([offsets[..., :4], offsets[..., 5:]], dim=-1)


def _encode(ellipses: Tensor, squares: Tensor, s: Tensor | None) -> Tensor:
    """The six offsets of Eq. 7 for the visibility ratio ``s``; ``s = None`` holds it at 1, so that
    ``delta_s = log((1 + 1) / 2) = 0`` and the other five are Eq. 6's."""
    ql = squares[..., 2]
    if s is None:
        s = torch.ones_like(ql)
    dx = s * (ellipses[..., 0] - squares[..., 0]) / ql
    dy = s * (ellipses[..., 1] - squares[..., 1]) / ql
    da = torch.log(2.0 * s * ellipses[..., 2] / ql)
    db = torch.log(2.0 * s * ellipses[..., 3] / ql)
    ds = torch.log((s + 1.0) / 2.0)
    dt = ellipses[..., 4] / math.pi
    return torch.stack([dx, dy, da, db, ds, dt], dim=-1)


def decoded_scale(delta_s: Tensor) -> Tensor:
    """``s' = 2 exp(delta_s) - 1`` (Eq. 8), clamped below at ``MIN_SCALE``."""
    return (2.0 * torch.exp(delta_s) - 1.0).clamp(min=MIN_SCALE)


def decode_ellipses(deltas: Tensor, squares: Tensor) -> Tensor:
    """Ellipses from offsets (Eq. 8): ``(..., 6)`` (Eq. 7 offsets) or ``(..., 5)`` (Eq. 6 offsets).

    ``E_x = Q_l/s' delta_x + Q_x``, ``E_a = Q_l/(2 s') exp(delta_a)``, ``E_Theta`` = the rectified
    ``pi delta_Theta``. The result is normalised (``a >= b``; an exchange rotates theta by pi/2).
    """
    ql = squares[..., 2]
    if deltas.shape[-1] == 6:
        s = decoded_scale(deltas[..., 4])
    elif deltas.shape[-1] == 5:
        s = torch.ones_like(ql)
    else:
        raise ValueError(f"ellipse offsets have 5 (Eq. 6) or 6 (Eq. 7) values, got shape {tuple(deltas.shape)}")
    ref = ql / s  # the whole-object reference length Q_l / s'
    cx = ref * deltas[..., 0] + squares[..., 0]
    cy = ref * deltas[..., 1] + squares[..., 1]
    a = 0.5 * ref * torch.exp(deltas[..., 2].clamp(max=LOG_SIZE_CLIP))
    b = 0.5 * ref * torch.exp(deltas[..., 3].clamp(max=LOG_SIZE_CLIP))
    theta = rectify_angle(math.pi * deltas[..., -1])
    return normalize_ellipses(torch.stack([cx, cy, a, b, theta], dim=-1))


def offset_sigmas_to_ellipse_sigmas(deltas: Tensor, laplace_scales: Tensor, squares: Tensor) -> Tensor:
    """1-sigma of ``(cx, cy, a, b, theta)`` (px, px, px, px, rad) from per-offset Laplace scales.

    Each offset ``delta_k`` has a Laplace posterior with scale ``b_k`` (std ``sqrt(2) b_k``),
    taken independent; the std is propagated to first order through Eq. 8 (the Jacobian of the
    decoding, including the dependence of every length on ``s'``)::

        sigma_cx^2 = (Q_l/s' sig_x)^2 + (Q_l delta_x ds'/s'^2 sig_s)^2,  ds' = 2 exp(delta_s)
        sigma_a^2  = (a sig_a)^2 + (a ds'/s' sig_s)^2                       (same for b)
        sigma_theta = pi sig_Theta

    When decoding exchanged the axes (``a < b`` before normalising) the sigmas of a and b are
    exchanged too. ``deltas`` and ``laplace_scales`` are ``(..., 6)`` (Eq. 7 offsets).
    """
    std = math.sqrt(2.0) * laplace_scales
    ql = squares[..., 2]
    s = decoded_scale(deltas[..., 4])
    ds = 2.0 * torch.exp(deltas[..., 4])
    ref = ql / s
    a = 0.5 * ref * torch.exp(deltas[..., 2].clamp(max=LOG_SIZE_CLIP))
    b = 0.5 * ref * torch.exp(deltas[..., 3].clamp(max=LOG_SIZE_CLIP))
    dlog_s = ds / s  # d log(s') / d delta_s
    s_cx = torch.hypot(ref * std[..., 0], ref * deltas[..., 0] * dlog_s * std[..., 4])
    s_cy = torch.hypot(ref * std[..., 1], ref * deltas[..., 1] * dlog_s * std[..., 4])
    s_a = a * torch.hypot(std[..., 2], dlog_s * std[..., 4])
    s_b = b * torch.hypot(std[..., 3], dlog_s * std[..., 4])
    swap = a < b
    s_major = torch.where(swap, s_b, s_a)
    s_minor = torch.where(swap, s_a, s_b)
    return torch.stack([s_cx, s_cy, s_major, s_minor, math.pi * std[..., 5]], dim=-1)


class EllipseCoder:
    """The ellipse offsets of the model, in the six slots of Eq. 7 either way (as torchvision's
    ``BoxCoder`` is the box-delta coder of its heads).

    ``visibility_scale=True``: Eq. 7, ``delta_s = log((s + 1) / 2)`` with the visibility ratio
    ``s = Q_l / E_l``. ``False``: the five offsets of Eq. 6 (Fig. 7 (a)-(d)): the ratio is held at
    ``s = 1``, which is ``delta_s = 0``, in the targets (:meth:`encode`) and in the predictions
    (:meth:`hold`), so decoding gives ``s' = 2 exp(0) - 1 = 1`` (Eq. 8).
    """

    def __init__(self, visibility_scale: bool = True):
        self.visibility_scale = bool(visibility_scale)

    def encode(self, ellipses: Tensor, squares: Tensor) -> Tensor:
        """Targets ``delta*`` ``(..., 6)`` of whole ellipses ``(..., 5)`` w.r.t. squares Q ``(..., 3)``."""
        return _encode(ellipses, squares, visibility_scale(squares, ellipses) if self.visibility_scale else None)

    def hold(self, offsets: Tensor) -> Tensor:
        """Predicted offsets ``(N, 6)`` with ``delta_s`` set to 0 when the ratio is held at 1 (else as given)."""
        if self.visibility_scale:
            return offsets
        return torch.cat([offsets[:, :4], torch.zeros_like(offsets[:, 4:5]), offsets[:, 5:]], dim=1)

    def decode(self, offsets: Tensor, squares: Tensor) -> Tensor:
        """Ellipses ``(..., 5)`` (px, rad) from held offsets (Eq. 8)."""
        return decode_ellipses(offsets, squares)

    def sigmas(self, offsets: Tensor, laplace_scales: Tensor, squares: Tensor) -> Tensor:
        """1-sigma of the decoded ellipses (:func:`offset_sigmas_to_ellipse_sigmas`)."""
        return offset_sigmas_to_ellipse_sigmas(offsets, laplace_scales, squares)
