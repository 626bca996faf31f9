"""The doubled-angle readout of the ellipse angle (beyond the paper).

The paper regresses the angle as one offset, ``delta_Theta = Theta / pi`` (Eq. 7), and rectifies the
residual rho (Eq. 10) so that axes at +pi/2 and -pi/2 cost nothing. The network's output is still one
number on a line for an angle on a circle. This readout predicts instead, from the same f_e, the
doubled-angle vector

    v = (cos 2 Theta, sin 2 Theta)

which is continuous in the axis direction (Theta and Theta + pi give the same v) and is decoded as
``Theta = atan2(v_y, v_x) / 2``. Its loss (:func:`detector.losses.angle_vector_loss`) is the squared
error of v, weighted per object by the elongation ``epsilon = (a - b) / (a + b)`` of its GT ellipse: a
near-round object's angle is close to noise and barely changes its ellipse, so it should barely pull the
readout. Circles (a == b, the ACFR apples) and box-only objects have no angle and are left out, as in L_e.

The shipped weights were trained without it; :func:`fit_angle_vector` fits the linear readout on their
frozen f_e in closed form (weighted ridge regression, the minimiser of the same loss plus an L2 term),
from rendered training images with the GT visible boxes as proposals (:func:`ellipse_features_on_boxes`,
``scripts/fit_angle_vector.py``).
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor


def doubled_angle_vectors(theta: Tensor) -> Tensor:
    """``(cos 2 theta, sin 2 theta)`` ``(..., 2)`` of axis angles ``theta`` (radians, any range)."""
    return torch.stack([torch.cos(2.0 * theta), torch.sin(2.0 * theta)], dim=-1)


def delta_theta_from_vectors(v: Tensor) -> Tensor:
    """The angle offset ``delta_Theta = Theta / pi`` (Eq. 7) of doubled-angle vectors ``(..., 2)``,
    ``Theta = atan2(v_y, v_x) / 2`` in ``(-pi/2, pi/2]``."""
    return torch.atan2(v[..., 1], v[..., 0]) / (2.0 * math.pi)


def elongation(ellipses: Tensor) -> Tensor:
    """``(a - b) / (a + b)`` of ellipses ``(..., 5)`` with ``a >= b``: 0 for a circle, towards 1 for a needle."""
    return (ellipses[..., 2] - ellipses[..., 3]) / (ellipses[..., 2] + ellipses[..., 3])


def with_vector_angle(offsets: Tensor, vectors: Tensor) -> Tensor:
    """Offsets ``(N, 6)`` with ``delta_Theta`` (the last) replaced by the angle of ``vectors`` (N, 2)."""
    return torch.cat([offsets[:, :-1], delta_theta_from_vectors(vectors)[:, None]], dim=1)


@torch.no_grad()
def ellipse_features_on_boxes(model: torch.nn.Module, image: Tensor, boxes: Tensor) -> Tensor:
    """f_e ``(N, representation_size)`` of an Ellipse R-CNN for ``boxes`` (N, 4) xyxy px of one
    ``(3, H, W)`` float image in [0, 1], taken as the proposals: the feature-region refinement, the
    square RoIs and the U-Net latent exactly as at inference (eval mode)."""
    heads = model.roi_heads
    images, _ = model.transform([image])
    features = model.backbone(images.tensors)
    shapes = images.image_sizes
    regression = heads.box_head(heads.box_roi_pool(features, [boxes], shapes))
    regions = heads.refined_boxes(regression, [boxes], shapes) if heads.refine_region else [boxes]
    (f14, f7), _ = heads.square_pool(features, regions, shapes)
    latent, _ = heads.ellipse_head.unet(f14, f7)
    return heads.ellipse_head.ellipse_mlp(latent)


def fit_angle_vector(features: np.ndarray, ellipses: np.ndarray, ridge: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """The linear readout ``v = W f + c`` minimising ``sum_i epsilon_i ||v_i - v*_i||^2 + ridge ||[W c]||^2``.

    ``features`` (N, R) f_e; ``ellipses`` (N, 5) their GT ellipses, normalised (``a >= b``); objects
    without a defined angle (``epsilon = 0`` or a NaN row) get weight 0. Returns ``W`` (2, R) and
    ``c`` (2,), float64. Raises ValueError when no object has an angle.
    """
    f = np.asarray(features, float)
    e = np.asarray(ellipses, float).reshape(-1, 5)
    if len(f) != len(e):
        raise ValueError(f"{len(f)} feature rows but {len(e)} ellipses")
    known = np.isfinite(e).all(axis=1)
    e = np.where(known[:, None], e, 1.0)  # a harmless unit circle where the ellipse is missing (weight 0)
    w = elongation(torch.from_numpy(e)).numpy()
    w = np.where(known & (w > 0), w, 0.0)
    if not (w > 0).any():
        raise ValueError("no object with a defined angle (every ellipse is a circle or missing)")
    xa = np.c_[f, np.ones(len(f))]
    y = doubled_angle_vectors(torch.from_numpy(e[:, 4])).numpy()
    a = (xa * w[:, None]).T @ xa + float(ridge) * np.eye(xa.shape[1])
    coef = np.linalg.solve(a, (xa * w[:, None]).T @ y)  # (R + 1, 2)
    return coef[:-1].T.copy(), coef[-1].copy()
