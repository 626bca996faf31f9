"""One colour per object id, shared by every output that shows objects (the Rerun recording, the ``.ply``
mesh), so an object has the same colour everywhere. Kept apart from :mod:`quadric_slam.rerun_log` so that
writing a mesh does not import Rerun."""
from __future__ import annotations

import colorsys
from collections.abc import Sequence

import numpy as np


def object_colors(ids: Sequence[int]) -> np.ndarray:
    """Distinct RGB colours (uint8, (N, 3)) per object id (golden-ratio hues)."""
    out = np.zeros((len(ids), 3), np.uint8)
    for k, i in enumerate(ids):
        r, g, b = colorsys.hsv_to_rgb((0.11 + 0.618034 * int(i)) % 1.0, 0.65, 0.95)
        out[k] = (int(255 * r), int(255 * g), int(255 * b))
    return out
