"""The automatic working scale of a native-scale model: a few cheap probe passes, then one choice.

The model is trained to see objects about ``fruit_px`` across (within the training scale jitter,
about 0.55-1.8x). A photo's objects may be 8 px or 1,000 px across, so the detector first runs
*probe* passes at a ladder of scales (:func:`probe_scales`: native, then 1/3, 1/9, ... while the
image keeps at least ``MIN_PROBE_SIDE`` px, and 3x only when nothing was found), each on at most a
few tiles. Every confident detection (score >= ``PROBE_SCORE``) whose size at its probe scale is
inside the band the model was trained on votes for the objects' native size. The probe with the
largest support wins (the sum of its votes' scores, each weighted by how close its size is to
``fruit_px``: a probe at which the objects are too large finds confident *parts* of them), and the
working scale brings the median native size of its votes to ``fruit_px`` (:func:`choose_working_scale`).
The target size is the model's ``target_fruit_px`` where it is set (a calibration: the size at
which the trained model detects best, which need not be the training crops' ``fruit_px``); the
vote band and weights stay relative to ``fruit_px``, the size the model was trained on.
A working scale close to the winning probe's (``SNAP_DOWN`` / ``SNAP_UP``) is snapped to it, so a
probe that covered the whole image is reused as the final pass.

The smaller probes run only where the native probe is not already the answer
(:func:`probe_settles`: it covered the image and its votes snap to it), which saves their passes on
the common photo whose fruit are near ``fruit_px``. With no confident detection at any probe, the
image is taken at native scale.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PROBE_SCORE = 0.5  # a probe detection votes when its score is at least this
BAND = (0.5, 2.0)  # ... and its diameter at the probe scale is within these multiples of fruit_px
SIZE_SIGMA = 0.35  # log-size width of a vote's weight around fruit_px (the training jitter is 0.55-1.8x)
LADDER = 3.0  # ratio between probe scales
MIN_PROBE_SIDE = 96  # px: no probe at a scale where the image's longer side falls below this
# A working scale within these factors of the winning probe's scale is snapped to it (and the probe
# reused): below it (objects larger than fruit_px) up to SNAP_DOWN, saving a pass at no loss (the
# training jitter covers 1.8x); above it (small objects, worth upsampling) only up to SNAP_UP.
SNAP_DOWN = 1.45
SNAP_UP = 1.25
MIN_SCALE, MAX_SCALE = 1.0 / 64, 4.0


@dataclass
class Probe:
    """One probe pass: its scale, whether it covered the whole image, and what it found
    (diameters in *native* px and scores of every detection)."""

    scale: float
    whole_image: bool
    diameters: np.ndarray
    scores: np.ndarray

    def votes(self, fruit_px: float) -> np.ndarray:
        """(N,) bool: the detections that vote (confident, and of a size the model sees well)."""
        d = np.asarray(self.diameters, float) * self.scale
        return (np.asarray(self.scores) >= PROBE_SCORE) & (d >= BAND[0] * fruit_px) & (d <= BAND[1] * fruit_px)

    def support(self, fruit_px: float) -> float:
        """Sum over the votes of score x closeness of the size to ``fruit_px`` (a log-normal bump of
        width ``SIZE_SIGMA``): a probe that sees the objects at the trained size outweighs one that
        sees parts of objects that are too large for it, or too small."""
        v = self.votes(fruit_px)
        d = np.asarray(self.diameters, float)[v] * self.scale
        closeness = np.exp(-0.5 * (np.log(d / fruit_px) / SIZE_SIGMA) ** 2)
        return float((np.asarray(self.scores)[v] * closeness).sum())


def probe_scales(width: int, height: int, upscale: bool = False) -> list[float]:
    """The ladder of probe scales for an image: ``[1, 1/3, 1/9, ...]`` down to ``MIN_PROBE_SIDE``,
    or ``[LADDER]`` for the second round (``upscale``), when the first found nothing."""
    if upscale:
        return [LADDER]
    long_side = max(width, height)
    scales = [1.0]
    while long_side * scales[-1] / LADDER >= MIN_PROBE_SIDE:
        scales.append(scales[-1] / LADDER)
    return scales


def probe_settles(probe: Probe, fruit_px: float, target_px: float | None = None) -> bool:
    """The first probe of the ladder is already the answer: it covered the whole image, its confident
    detections vote, and the working scale they give snaps to the probe's own (see
    :func:`choose_working_scale`). The smaller probes are then not run: at 1/3 of this scale the
    median object that voted here (25-46 px when the scale snaps) falls below the band, so a smaller
    probe could only win on other, about 3x larger objects in the same image, and the choice keeps one
    scale per image anyway."""
    if not probe.whole_image or probe.support(fruit_px) <= 0:
        return False
    return choose_working_scale([probe], fruit_px, target_px)[1] is probe


def choose_working_scale(probes: list[Probe], fruit_px: float,
                         target_px: float | None = None) -> tuple[float, Probe | None]:
    """``(working scale, the probe to reuse as the final pass or None)`` from the probes: the scale
    that brings the winning probe's median voting object to ``target_px`` (None: ``fruit_px``).

    No vote anywhere: ``(1.0, the native probe if it covered the whole image)``.
    """
    best = max(probes, key=lambda p: p.support(fruit_px), default=None)
    if best is None or best.support(fruit_px) <= 0:
        native = next((p for p in probes if p.scale == 1.0 and p.whole_image), None)
        return 1.0, native
    median = float(np.median(np.asarray(best.diameters, float)[best.votes(fruit_px)]))
    target = float(fruit_px if target_px is None else target_px)
    scale = float(np.clip(target / median, MIN_SCALE, MAX_SCALE))
    if best.scale / SNAP_DOWN <= scale <= best.scale * SNAP_UP:
        return best.scale, best if best.whole_image else None
    return scale, None
