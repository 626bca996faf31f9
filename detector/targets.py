"""The training targets every detector of the project takes (:mod:`detector.model`, :mod:`detector.baselines`).

Per image: ``boxes`` (N, 4) visible boxes xyxy px, ``labels`` (N,) int64, ``ellipses`` (N, 5) whole
objects (px, rad), optional ``ellipse_known`` / ``angle_known`` (N,) bool (box-only objects, circles)
and, for the Mask R-CNN baselines, ``masks`` (N, H, W).
"""
from __future__ import annotations

import torch
from torch import Tensor


def check_targets(targets: list[dict[str, Tensor]], n_images: int) -> None:
    """``ValueError`` unless ``targets`` are one dict per image with ``boxes`` (N, 4) visible xyxy px
    (x1 > x0, y1 > y0), ``ellipses`` (N, 5) whole objects with positive axes and, where given,
    ``ellipse_known`` / ``angle_known`` (N,) bool."""
    if len(targets) != n_images:
        raise ValueError(f"got {len(targets)} targets for {n_images} images")
    for i, t in enumerate(targets):
        for key, width in (("boxes", 4), ("ellipses", 5)):
            if key not in t:
                raise ValueError(f"target {i}: missing {key!r}")
            v = t[key]
            if v.ndim != 2 or v.shape[1] != width:
                raise ValueError(f"target {i}: {key!r} must be (N, {width}), got {tuple(v.shape)}")
        if t["boxes"].shape[0] != t["ellipses"].shape[0]:
            raise ValueError(f"target {i}: {t['boxes'].shape[0]} boxes but {t['ellipses'].shape[0]} ellipses")
        b = t["boxes"]
        if b.numel() and bool(((b[:, 2] <= b[:, 0]) | (b[:, 3] <= b[:, 1])).any()):
            raise ValueError(f"target {i}: degenerate box (x1 <= x0 or y1 <= y0)")
        if t["ellipses"].numel() and bool((t["ellipses"][:, 2:4] <= 0).any()):
            raise ValueError(f"target {i}: ellipse axes must be positive")
        for key in ("ellipse_known", "angle_known"):
            if key in t and (t[key].dtype != torch.bool or t[key].shape != t["boxes"].shape[:1]):
                raise ValueError(f"target {i}: {key!r} must be a (N,) bool tensor")
