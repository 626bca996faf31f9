"""Refinement of the final ellipses from the input image's own pixels (beyond the paper).

The native-scale detector works at a scale where objects are about ``fruit_px`` (32) across: a
512 px render with 140 px fruit, or a 12 MP photo, is brought down 4-10x before the ellipse is
regressed, and the angle of an elongated fruit is read from a 32 px object. The second-stage
refiner (:mod:`detector.ellipse_refinement`) reads the same working-scale features. This third stage
reads what the working scale threw away: a crop of the *input* image around each final ellipse.

- **The crop** (:func:`crop_frames`, :func:`extract_crops`): an axis-aligned square centred on the
  detected ellipse, of side ``L = CROP_EXTENT * 2a`` (input px), resampled to ``CROP_PX`` x
  ``CROP_PX`` (from an image pyramid level, so a large object is not aliased), zero outside the image
  (the zero padding of Sec. IV-C).
- **The head** (:class:`detector.heads.PixelRefinerHead`): a small CNN over the crop, joined by the
  detection's own shape (:func:`crop_code`), gives six corrections (:func:`apply_corrections`): the
  centre shift in units of L, log factors of the two semi-axes, and a shift of the doubled-angle
  vector ``(cos 2 theta, sin 2 theta)`` (no wrap at +-pi/2). The output layer starts at zero.
- **Both ways round** (:func:`refine_with_pixels`, ``mirror``, on by default): the head also reads each
  crop mirrored left-right (it was fitted on mirrored crops too), and the two refined ellipses are
  averaged (:func:`quadric_slam.ellipse.mean_ellipse_pairs`, as the flip TTA fuses its passes).
  The result then mirrors exactly with the image; it costs a second pass of the small head only.
- **When** (:func:`applies_at`): only on images whose working scale is at most
  :data:`MAX_WORKING_SCALE`, where the input holds at least ``1 / MAX_WORKING_SCALE`` times the
  detector's pixels across an object. Elsewhere the crop would hold nothing the features lacked.
- **The loss** (:func:`ellipse_pair_loss`): a smooth L1 of the centre error and of the Frobenius
  distance of the shape square roots ``R diag(a, b) R^T`` (the 2D Gaussian Wasserstein distance's
  two terms), both over the GT's mean radius: an angle error costs in proportion to the GT's
  elongation ``a - b``, so circles (the ACFR apples) need no angle mask.

It is fitted on the frozen detector by ``scripts/fit_pixel_refiner.py`` from the detector's own final
detections on training images (:func:`fit_pixel_refiner`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from quadric_slam.ellipse import mean_ellipse_pairs

from .ellipse_coder import normalize_ellipses
from .set_weights import set_row_weights

#: the crop's side at the head's input (px)
CROP_PX = 96
#: the crop's side over the detected ellipse's major diameter 2a
CROP_EXTENT = 1.5
#: a crop is never smaller than this (input px), so a tiny detection still shows its surroundings
MIN_CROP_SIDE = 8.0
#: the head runs only where the working scale (input px -> model px) is at most this
MAX_WORKING_SCALE = 0.6
#: the head's six outputs are the corrections divided by these: centre shift (dx, dy) / L,
#: log a'/a, log b'/b and the shift of the doubled-angle vector (cos 2 theta, sin 2 theta)
CORRECTION_SCALES = (0.05, 0.05, 0.1, 0.1, 0.25, 0.25)
#: corrections are clamped to this many scale units (at most 0.15 L, a factor exp(0.3), and a
#: doubled-angle shift of 0.75)
MAX_CORRECTION = 3.0
#: the code's size term is log(2a / this): 0 for an object as large in the input as in the crop
CODE_SIZE_PX = CROP_PX / CROP_EXTENT


def applies_at(scale: float) -> bool:
    """Whether the pixel refiner runs on an image detected at working ``scale``."""
    return math.isfinite(scale) and 0 < scale <= MAX_WORKING_SCALE


def crop_frames(ellipses: np.ndarray) -> np.ndarray:
    """``(N, 3)`` crop squares ``(cx, cy, L)`` (input px) of ellipses ``(N, 5)``: centred on each
    ellipse, side ``L = max(CROP_EXTENT * 2a, MIN_CROP_SIDE)``."""
    e = np.asarray(ellipses, float).reshape(-1, 5)
    side = np.maximum(CROP_EXTENT * 2.0 * np.maximum(e[:, 2], e[:, 3]), MIN_CROP_SIDE)
    return np.stack([e[:, 0], e[:, 1], side], axis=1)


def image_pyramid(image: np.ndarray, min_factor: float) -> list[np.ndarray]:
    """``[image, pyrDown(image), ...]``: enough levels that a crop taken at ``min_factor`` (crop px per
    input px) is resampled from some level by a factor in (1/2, 1]."""
    levels = [image]
    while min_factor * 2 ** len(levels) <= 1.0 and min(levels[-1].shape[:2]) >= 4:
        levels.append(cv2.pyrDown(levels[-1]))
    return levels


def extract_crops(image: np.ndarray, frames: np.ndarray, out_px: int = CROP_PX,
                  pyramid: list[np.ndarray] | None = None) -> np.ndarray:
    """``(N, out_px, out_px, 3)`` uint8: the crop square of each frame ``(cx, cy, L)`` of the RGB
    ``image`` (pixel centres at integers), bilinear from the pyramid level whose pixels are nearest
    the crop's (so at most a 2x reduction from that level), zero outside the image."""
    frames = np.asarray(frames, float).reshape(-1, 3)
    out = np.zeros((len(frames), out_px, out_px, 3), np.uint8)
    if not len(frames):
        return out
    factors = out_px / frames[:, 2]  # crop px per input px
    levels = pyramid if pyramid is not None else image_pyramid(image, float(factors.min()))
    for k, ((cx, cy, side), f) in enumerate(zip(frames, factors)):
        level = int(min(len(levels) - 1, max(0, math.floor(math.log2(max(1e-9, 1.0 / f))))))
        src, s = levels[level], 0.5 ** level  # pyrDown: x_level = (x + 0.5) / 2 - 0.5 per level
        # crop pixel u (0..out_px-1) covers input [x_lo + u step, x_lo + (u + 1) step], x_lo = cx - side / 2
        step = side / out_px
        x0 = cx - side / 2.0 + 0.5 * step
        y0 = cy - side / 2.0 + 0.5 * step
        # input x -> level x: (x + 0.5) * s - 0.5
        m = np.array([[step * s, 0.0, (x0 + 0.5) * s - 0.5], [0.0, step * s, (y0 + 0.5) * s - 0.5]])
        out[k] = cv2.warpAffine(src, m, (out_px, out_px), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
    return out


def crops_to_tensor(crops: np.ndarray) -> Tensor:
    """``(N, H, W, 3)`` uint8 -> ``(N, 3, H, W)`` float32 in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(crops)).permute(0, 3, 1, 2).float().div_(255.0)


def _as_tensor(x: np.ndarray | Tensor) -> Tensor:
    return x if isinstance(x, Tensor) else torch.as_tensor(np.asarray(x, float))


def relative_ellipses(ellipses: np.ndarray | Tensor, frames: np.ndarray | Tensor) -> Tensor:
    """``(N, 5)`` float32: ellipses in their crop's frame, units of L: ``((cx - f_x) / L, (cy - f_y) / L,
    a / L, b / L, theta)``."""
    e, f = _as_tensor(ellipses).float(), _as_tensor(frames).float()
    side = f[:, 2]
    return torch.stack([(e[:, 0] - f[:, 0]) / side, (e[:, 1] - f[:, 1]) / side, e[:, 2] / side, e[:, 3] / side,
                        e[:, 4]], dim=1)


def absolute_ellipses(rel: Tensor, frames: np.ndarray | Tensor) -> Tensor:
    """The inverse of :func:`relative_ellipses`: input px, float64."""
    f = _as_tensor(frames).double()
    r, side = rel.double(), f[:, 2]
    return torch.stack([f[:, 0] + r[:, 0] * side, f[:, 1] + r[:, 1] * side, r[:, 2] * side, r[:, 3] * side,
                        r[:, 4]], dim=1)


def crop_code(rel: Tensor, frames: np.ndarray | Tensor) -> Tensor:
    """``(N, 4)``: the detection's own shape for the head: ``log(b / a)``, ``cos 2 theta``,
    ``sin 2 theta`` and ``log(2a / CODE_SIZE_PX)`` (its size in input pixels: how much detail the crop
    has), from its relative ellipse ``rel`` and crop ``frames``."""
    f = _as_tensor(frames).float()
    a = rel[:, 2].clamp(min=1e-6)
    b = rel[:, 3].clamp(min=1e-6)
    return torch.stack([torch.log(b / a), torch.cos(2 * rel[:, 4]), torch.sin(2 * rel[:, 4]),
                        torch.log(2 * a * f[:, 2] / CODE_SIZE_PX)], dim=1)


def apply_corrections(rel: Tensor, outputs: Tensor, clamp: bool = True) -> Tensor:
    """Relative ellipses ``rel`` (N, 5) moved by the head's ``outputs`` (N, 6), not normalised (a may
    be under b; :func:`detector.ellipse_coder.normalize_ellipses` does that):
    ``c += (o_x, o_y) * 0.05``, ``a *= exp(0.1 o_a)``, ``b *= exp(0.1 o_b)``, and the doubled-angle
    vector ``(cos 2 theta, sin 2 theta) + 0.25 (o_c, o_s)`` gives the new angle."""
    o = outputs.to(rel.dtype)
    if clamp:
        o = o.clamp(-MAX_CORRECTION, MAX_CORRECTION)
    o = o * torch.tensor(CORRECTION_SCALES, dtype=rel.dtype, device=rel.device)
    vc = torch.cos(2 * rel[:, 4]) + o[:, 4]
    vs = torch.sin(2 * rel[:, 4]) + o[:, 5]
    theta = 0.5 * torch.atan2(vs, vc)
    return torch.stack([rel[:, 0] + o[:, 0], rel[:, 1] + o[:, 1], rel[:, 2] * torch.exp(o[:, 2]),
                        rel[:, 3] * torch.exp(o[:, 3]), theta], dim=1)


def shape_root(ellipses: Tensor) -> Tensor:
    """``(N, 2, 2)``: ``R diag(a, b) R^T``, the square root of the ellipse's shape matrix (the same for
    any angle of a circle, and for the two ways of writing an ellipse: a, b swapped and theta + pi/2)."""
    c, s = torch.cos(ellipses[:, 4]), torch.sin(ellipses[:, 4])
    a, b = ellipses[:, 2], ellipses[:, 3]
    xx = a * c * c + b * s * s
    yy = a * s * s + b * c * c
    xy = (a - b) * c * s
    return torch.stack([torch.stack([xx, xy], -1), torch.stack([xy, yy], -1)], -2)


def ellipse_pair_loss(pred: Tensor, gt: Tensor) -> Tensor:
    """``(N,)``: smooth L1 (beta 0.05) of ``|c_p - c_g|`` plus smooth L1 of ``||S_p - S_g||_F``, both over
    the GT's mean radius ``sqrt(a b)``; ``S`` is :func:`shape_root`. Any consistent unit."""
    r = torch.sqrt(gt[:, 2] * gt[:, 3]).clamp(min=1e-6)
    centre = torch.linalg.vector_norm(pred[:, :2] - gt[:, :2], dim=1) / r
    shape = torch.linalg.matrix_norm(shape_root(pred) - shape_root(gt)) / r
    zero = torch.zeros_like(centre)
    return F.smooth_l1_loss(centre, zero, beta=0.05, reduction="none") + F.smooth_l1_loss(
        shape, zero, beta=0.05, reduction="none")


def mirror_relative(rel: Tensor) -> Tensor:
    """Relative ellipses (:func:`relative_ellipses`) of the crop mirrored left-right (``x -> -x``,
    ``theta -> -theta``; the crop is symmetric about its frame's centre). Its own inverse."""
    return rel * torch.tensor([-1.0, 1.0, 1.0, 1.0, -1.0], dtype=rel.dtype, device=rel.device)


@torch.no_grad()
def refine_with_pixels(head: torch.nn.Module, image: np.ndarray, ellipses: np.ndarray,
                       batch_size: int = 128, mirror: bool = True) -> np.ndarray:
    """``(N, 5)`` the ``ellipses`` (input px, normalised) of one RGB uint8 ``image`` refined by ``head``
    (a :class:`detector.heads.PixelRefinerHead` in eval mode) from their crops. With ``mirror`` the head
    also reads each crop mirrored (it was fitted on mirrored crops too), and the two refined ellipses
    are averaged (:func:`quadric_slam.ellipse.mean_ellipse_pairs`): twice the head's time, a smaller error (see
    ``results/pixel_refinement/README.md``)."""
    ellipses = np.asarray(ellipses, float).reshape(-1, 5)
    if not len(ellipses):
        return ellipses.copy()
    frames = crop_frames(ellipses)
    pyramid = image_pyramid(image, float((CROP_PX / frames[:, 2]).min()))
    rel = relative_ellipses(ellipses, frames)
    dev = next(head.parameters()).device
    out = []
    for i in range(0, len(ellipses), batch_size):
        sl = slice(i, i + batch_size)
        x = crops_to_tensor(extract_crops(image, frames[sl], CROP_PX, pyramid)).to(dev)
        refined = apply_corrections(rel[sl], head(x, crop_code(rel[sl], frames[sl]).to(dev)).float().cpu())
        if mirror:
            rel_m = mirror_relative(rel[sl])
            o_m = head(x.flip(-1), crop_code(rel_m, frames[sl]).to(dev)).float().cpu()
            back = mirror_relative(apply_corrections(rel_m, o_m))
            refined = torch.from_numpy(mean_ellipse_pairs(refined.double().numpy(), back.double().numpy()))
        out.append(refined)
    refined = normalize_ellipses(absolute_ellipses(torch.cat(out), frames))
    return refined.numpy()


@dataclass
class PixelRefinerSamples:
    """Final detections of a frozen detector on one training set, each matched to its GT ellipse, with
    the images they came from (kept as pyramids, :func:`image_pyramid`)."""

    pyramids: list[list[np.ndarray]]  # per image: RGB uint8 levels
    image_index: np.ndarray  # (N,) int: the image of each detection
    ellipses: np.ndarray  # (N, 5) the detected ellipses, input px
    gt: np.ndarray  # (N, 5) their GT ellipses, input px
    scales: np.ndarray  # (N,) the working scale of each detection's image

    def __len__(self) -> int:
        return len(self.image_index)


def jitter_ellipses(ellipses: np.ndarray, rng: np.random.Generator, centre: float = 0.04, log_axes: float = 0.06,
                    angle: float = math.radians(8.0)) -> np.ndarray:
    """Ellipses moved at random as a detector's error: centre by N(0, centre * a) px on each axis, each
    semi-axis by a factor exp(N(0, log_axes)), the angle by N(0, angle) rad."""
    e = np.array(ellipses, float).reshape(-1, 5)
    n = len(e)
    e[:, :2] += rng.normal(0.0, centre, (n, 2)) * e[:, 2:3]
    e[:, 2:4] *= np.exp(rng.normal(0.0, log_axes, (n, 2)))
    e[:, 4] += rng.normal(0.0, angle, n)
    return e


def sample_batch(samples: PixelRefinerSamples, idx: np.ndarray, rng: np.random.Generator | None = None,
                 flip: np.ndarray | None = None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``(crops (B, 3, P, P), codes (B, 4), rel (B, 5), rel_gt (B, 5))`` of samples ``idx``: each
    detection (jittered by :func:`jitter_ellipses` when ``rng`` is given) with its crop and its GT in
    the crop's frame; rows of ``flip`` (bool, B) mirrored left-right (crop, x and angle)."""
    pred = samples.ellipses[idx]
    if rng is not None:
        pred = jitter_ellipses(pred, rng)
    frames = crop_frames(pred)
    crops = np.zeros((len(idx), CROP_PX, CROP_PX, 3), np.uint8)
    img = samples.image_index[idx]
    for k in np.unique(img):
        rows = np.flatnonzero(img == k)
        pyr = samples.pyramids[k]
        crops[rows] = extract_crops(pyr[0], frames[rows], CROP_PX, pyr)
    x = crops_to_tensor(crops)
    rel = relative_ellipses(pred, frames)
    rel_gt = relative_ellipses(samples.gt[idx], frames)
    if flip is not None and flip.any():
        f = torch.from_numpy(np.asarray(flip, bool))
        x[f] = x[f].flip(-1)
        rel[f] = mirror_relative(rel[f])
        rel_gt[f] = mirror_relative(rel_gt[f])
    return x, crop_code(rel, frames), rel, rel_gt


def fit_pixel_refiner(head: torch.nn.Module, sets: list[PixelRefinerSamples], epochs: int = 8, lr: float = 2e-3,
                      batch_size: int = 128, weight_decay: float = 1e-4, seed: int = 0,
                      set_weights: list[float] | None = None, log=print) -> list[float]:
    """Fit ``head`` (a :class:`detector.heads.PixelRefinerHead`, in place) on ``sets`` by
    :func:`ellipse_pair_loss` of the corrected ellipses against their GT, in each crop's frame: each
    epoch draws ``sum(len(sets))`` samples, every set carrying a total weight in proportion to
    ``set_weights`` (default: the same), each detection jittered (:func:`jitter_ellipses`) and mirrored
    with probability 1/2; AdamW with a cosine schedule. Returns the mean loss of each epoch."""
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    sizes = [len(s) for s in sets]
    w = set_row_weights(sizes, set_weights).double().numpy()
    p = w / w.sum()
    offsets = np.cumsum([0] + sizes)
    n = int(offsets[-1])
    steps = max(1, epochs * (n // batch_size))
    opt = torch.optim.AdamW(head.parameters(), lr=lr, weight_decay=weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.1)
    history = []
    for epoch in range(epochs):
        head.train()
        total = 0.0
        for _ in range(n // batch_size):
            rows = rng.choice(n, size=batch_size, p=p)
            which = np.searchsorted(offsets, rows, side="right") - 1
            parts = []
            for k in np.unique(which):
                sel = rows[which == k] - offsets[k]
                parts.append(sample_batch(sets[k], sel, rng, rng.random(len(sel)) < 0.5))
            x, code, rel, rel_gt = (torch.cat(t) for t in zip(*parts))
            loss = ellipse_pair_loss(apply_corrections(rel, head(x, code)), rel_gt).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            total += float(loss.detach())
        history.append(total / max(1, n // batch_size))
        log(f"epoch {epoch + 1}/{epochs}: loss {history[-1]:.4f}")
    head.eval()
    return history
