"""Native-scale training crops from a weighted mixture of sets (renders, real photos).

A native-scale model (``ModelConfig.image_size == 0``) sees objects at about ``fruit_px`` across,
whatever the camera. Each training set has its own typical object size (the median over its
annotations, :func:`median_object_px`), so each sample is drawn at the scale that brings that
median to ``fruit_px``, times a log-uniform scale jitter (``TrainConfig.scale_jitter``), and cut to
a crop of at most ``crop_size`` px square. The whole sample (resize, flip, rotation, crop) is one
affine map, applied with :func:`detector.augment.apply_affine`, so ellipses stay exact and the
visible boxes follow the masks where the set has them.

Rotations: sets with visible masks get any angle; sets with boxes only (real photos) get
multiples of 90 deg (and flips), under which an axis-aligned box stays exact.

What each kind of annotation trains (the target's ``ellipse_known`` / ``angle_known`` flags,
used by :class:`detector.model.EllipseRoIHeads`):

* a whole ellipse (renders): everything;
* a circle (``a == b``, ACFR apples): everything except the angle term of L_e and L_sigma;
* a visible box only (Pear640): the RPN, the box head (refinement) and the classifier; no ellipse,
  occlusion or sigma loss (there is no whole-object target to learn from).

The mixture is a virtual epoch of ``samples_per_epoch`` indices split into one block per set in
proportion to the weights; block ``k``'s index ``i`` in epoch ``e`` takes image
``(i + e * block_k) mod n_k`` of set ``k``, so over epochs every image of every set is used.
Every sample's randomness is seeded by ``(seed, epoch, index)`` alone (exact resume).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .augment import (AugmentParams, Sample, apply_affine, compose_affine, hflip_affine, resize_affine,
                      rotation_affine, shift_affine, transform_box_corners)
from .dataset import EllipseDetectionDataset, image_to_tensor, make_target
from .photometric import PhotometricParams, jitter_appearance


def object_diameters(boxes: np.ndarray, ellipses: np.ndarray) -> np.ndarray:
    """Per object the diameter in px: ``2 sqrt(a b)`` of its ellipse, else ``sqrt(w h)`` of its box."""
    e = np.asarray(ellipses, float).reshape(-1, 5)
    b = np.asarray(boxes, float).reshape(-1, 4)
    box_d = np.sqrt(np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None))
    with np.errstate(invalid="ignore"):
        ell_d = 2.0 * np.sqrt(e[:, 2] * e[:, 3])
    return np.where(np.isfinite(ell_d), ell_d, box_d)


def median_object_px(dataset: EllipseDetectionDataset) -> float:
    """Median object diameter (px) over every annotation of a set (NaN when it has none)."""
    d = [object_diameters(r.boxes, r.ellipses) for r in dataset.records if len(r.boxes)]
    return float(np.median(np.concatenate(d))) if d else math.nan


@dataclass(frozen=True)
class CropParams:
    """Scale, crop and augmentation of native-scale training samples."""

    crop_size: int = 224
    fruit_px: float = 40.0
    scale_jitter: tuple[float, float] = (0.55, 1.8)
    flip_prob: float = 0.5
    rotation_prob: float = 0.5
    max_rotation_deg: float = 180.0
    object_focus: float = 0.8  # probability that the crop is placed around a random object
    photometric: PhotometricParams | None = PhotometricParams()
    min_visible_fraction: float = 0.2
    min_visible_pixels: int = 16


class MixedCropDataset(torch.utils.data.Dataset):
    """Weighted mixture of sets, sampled as native-scale crops (see the module docstring).

    ``sample(i, epoch, augment)`` returns ``(image (3, h, w) float, target)``; the target adds to
    :func:`detector.dataset.make_target` the (N,) bool ``ellipse_known`` and ``angle_known``.
    """

    def __init__(self, sets: list[EllipseDetectionDataset], weights: list[float] | None, params: CropParams,
                 seed: int = 0, samples_per_epoch: int = 0):
        if not sets:
            raise ValueError("MixedCropDataset needs at least one set")
        w = np.ones(len(sets)) if not weights else np.asarray(weights, float)
        if len(w) != len(sets) or (w < 0).any() or w.sum() <= 0:
            raise ValueError(f"need one non-negative weight per set ({len(sets)}), got {list(w)}")
        self.sets = sets
        self.params = params
        self.seed = int(seed)
        total = int(samples_per_epoch) if samples_per_epoch > 0 else sum(len(s) for s in sets)
        self.blocks = np.floor(w / w.sum() * total + 0.5).astype(int)
        self.starts = np.concatenate([[0], np.cumsum(self.blocks)])
        medians = [median_object_px(s) for s in sets]
        # a set without annotations (pure negatives) is taken at native scale
        self.base_scales = [params.fruit_px / m if math.isfinite(m) and m > 0 else 1.0 for m in medians]
        self.median_px = medians

    def __len__(self) -> int:
        return int(self.starts[-1])

    def locate(self, i: int, epoch: int) -> tuple[int, int]:
        """``(set k, image j)`` of virtual index ``i`` in ``epoch``."""
        k = int(np.searchsorted(self.starts, i, side="right") - 1)
        n = len(self.sets[k])
        return k, int((i - self.starts[k] + epoch * self.blocks[k]) % n)

    def crop_affine(self, rng: np.random.Generator, width: int, height: int, boxes: np.ndarray, scale: float,
                    any_rotation: bool, augment: bool) -> tuple[np.ndarray, int, int]:
        """The affine map source image -> crop and the crop's ``(w, h)``."""
        p = self.params
        sw, sh = max(1, int(round(width * scale))), max(1, int(round(height * scale)))
        ow, oh = min(p.crop_size, sw), min(p.crop_size, sh)
        u = rng.random(8)
        maps = [resize_affine(width, height, sw, sh)]
        if augment and u[0] < p.flip_prob:
            maps.append(hflip_affine(sw))
        boxes = transform_box_corners(boxes, compose_affine(*maps))  # in the scaled (flipped) image
        # the crop window: around a random object (jittered), else anywhere
        if len(boxes) and u[1] < p.object_focus:
            b = boxes[int(u[2] * len(boxes)) % len(boxes)]
            cx = 0.5 * (b[0] + b[2]) + (u[3] - 0.5) * ow
            cy = 0.5 * (b[1] + b[3]) + (u[4] - 0.5) * oh
            x0, y0 = cx - ow / 2.0, cy - oh / 2.0
        else:
            x0, y0 = u[3] * (sw - ow), u[4] * (sh - oh)
        x0 = float(np.clip(np.round(x0), 0, sw - ow))
        y0 = float(np.clip(np.round(y0), 0, sh - oh))
        maps.append(shift_affine(-x0, -y0))
        if augment and u[5] < p.rotation_prob:
            if any_rotation:
                angle = np.deg2rad((2 * u[6] - 1) * p.max_rotation_deg)
            else:  # boxes only: quarter turns keep an axis-aligned box exact (half turns off the square)
                quarter = int(u[6] * 4) % 4 if ow == oh else 2 * (int(u[6] * 2) % 2)
                angle = quarter * np.pi / 2
            if angle != 0.0:
                maps.append(rotation_affine(angle, ow, oh))
        return compose_affine(*maps), ow, oh

    def sample(self, i: int, epoch: int = 0, augment: bool = True) -> tuple[torch.Tensor, dict]:
        k, j = self.locate(int(i), int(epoch))
        data = self.sets[k]
        rec = data.records[j]
        rng = np.random.default_rng([self.seed, int(epoch), int(i)])
        p = self.params
        lo, hi = p.scale_jitter
        jitter = math.exp(math.log(lo) + rng.random() * (math.log(hi) - math.log(lo))) if augment else 1.0
        scale = self.base_scales[k] * jitter
        masks = rec.decode_masks()
        raw = Sample(data.image(j), rec.boxes, rec.ellipses, masks, rec.angle_known)
        a, ow, oh = self.crop_affine(rng, rec.width, rec.height, np.asarray(rec.boxes, float).reshape(-1, 4),
                                     scale, masks is not None, augment)
        out = apply_affine(raw, a, ow, oh, AugmentParams(min_visible_fraction=p.min_visible_fraction,
                                                          min_visible_pixels=p.min_visible_pixels))
        image = out.image
        if augment and p.photometric is not None:
            image = jitter_appearance(image, rng, p.photometric)
        return image_to_tensor(image), make_mixed_target(out)

    def __getitem__(self, i: int) -> tuple[torch.Tensor, dict]:
        return self.sample(i, 0, augment=False)


def make_mixed_target(sample: Sample) -> dict:
    """The model's target of a sample, with ``ellipse_known`` / ``angle_known`` and unknown ellipses
    replaced by the inscribed ellipse of their box (a finite placeholder; the flags mask it out)."""
    e = np.asarray(sample.ellipses, float).reshape(-1, 5).copy()
    known = np.isfinite(e).all(axis=1)
    b = np.asarray(sample.boxes, float).reshape(-1, 4)
    if (~known).any():
        bb = b[~known]
        half = 0.5 * np.maximum(bb[:, 2:] - bb[:, :2], 1.0)
        e[~known] = np.column_stack([0.5 * (bb[:, 0] + bb[:, 2]), 0.5 * (bb[:, 1] + bb[:, 3]),
                                     half.max(axis=1), half.min(axis=1), np.zeros(len(bb))])
    angle = known if sample.angle_known is None else (known & np.asarray(sample.angle_known, bool))
    t = make_target(b, e)
    t["ellipse_known"] = torch.as_tensor(known, dtype=torch.bool)
    t["angle_known"] = torch.as_tensor(angle, dtype=torch.bool)
    return t
