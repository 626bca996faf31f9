"""Per-row loss weights that give each training set a chosen share of the total, whatever its size.

Used by the fits of the second-stage heads on the frozen detector (:func:`detector.rescoring.fit_rescorer`,
:func:`detector.ellipse_refinement.fit_refiner`): a set of many detections must not drown a small one.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from quadric_slam.errors import InputError


def set_row_weights(sizes: list[int], set_weights: list[float] | None = None) -> torch.Tensor:
    """``(sum(sizes),)`` float32: the weight of each row of the sets concatenated in order, so that set ``k``
    carries ``set_weights[k] / sum(set_weights)`` of the total (default: every set the same) and the mean
    weight is 1. Raises ``ValueError`` unless ``set_weights`` has one positive number per set."""
    share = np.asarray(set_weights if set_weights is not None else [1.0] * len(sizes), dtype=float)
    if len(share) != len(sizes) or not (share > 0).all():
        raise ValueError(f"set_weights must be {len(sizes)} positive numbers, got {set_weights}")
    share = share / share.sum()
    n = sum(sizes)
    return torch.cat([torch.full((k,), float(f) * n / max(k, 1)) for k, f in zip(sizes, share)])


def parse_set_weights(text: str | None, n_sets: int) -> list[float]:
    """``--set-weights``: one positive number per ``--train-set`` (default: all 1)."""
    if text is None:
        return [1.0] * n_sets
    try:
        out = [float(x) for x in text.split(",")]
    except ValueError:
        raise InputError("--set-weights", None, None, f"expected comma-separated numbers, got {text!r}") from None
    if len(out) != n_sets or any(not (v > 0 and math.isfinite(v)) for v in out):
        raise InputError("--set-weights", None, None,
                         f"expected {n_sets} positive numbers, one per --train-set, got {text!r}")
    return out
