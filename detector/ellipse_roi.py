"""Feature regions of the ellipse stage (Sec. IV-A, IV-C): RoIAlign over the extended square Q
with zero padding outside the (refined) visible box, and the occlusion-pattern targets in Q.

A square Q of side ``Q_l`` sampled at ``n x n`` cells has cell size ``r = Q_l / n`` (the
resizing factor of Sec. IV-C); cell ``(i, j)`` (row i, column j) covers
``[Q_x0 + j r, Q_x0 + (j+1) r) x [Q_y0 + i r, Q_y0 + (i+1) r)`` in pixels, exactly the bins of
torchvision's RoIAlign over Q.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torchvision.ops import MultiScaleRoIAlign
from torchvision.ops.poolers import initLevelMapper

from .ellipse_coder import boxes_to_squares, squares_to_boxes


def extended_square_boxes(boxes: Tensor) -> Tensor:
    """The extended squares Q of boxes ``(N, 4)`` xyxy, as boxes ``(N, 4)`` xyxy (pixels)."""
    return squares_to_boxes(boxes_to_squares(boxes))


def visible_cell_mask(boxes: Tensor, square_boxes: Tensor, n: int) -> Tensor:
    """Cells of the ``n x n`` grid over Q that the visible box covers (``(N, n, n)`` bool).

    Sec. IV-C: the limits of the smallest cell rectangle enclosing the resized visible region are
    ``floor`` of its start and ``ceil`` of its end in grid units (the paper's
    ``floor(-w / 2r)``, ``ceil(w / 2r)`` about the centre), so partially covered cells are kept;
    everything else in Q is zero-padded.
    """
    r = (square_boxes[:, 2] - square_boxes[:, 0]).clamp(min=1e-6) / n
    gx0 = torch.floor((boxes[:, 0] - square_boxes[:, 0]) / r)
    gx1 = torch.ceil((boxes[:, 2] - square_boxes[:, 0]) / r)
    gy0 = torch.floor((boxes[:, 1] - square_boxes[:, 1]) / r)
    gy1 = torch.ceil((boxes[:, 3] - square_boxes[:, 1]) / r)
    idx = torch.arange(n, device=boxes.device, dtype=boxes.dtype)
    cols = (idx[None, :] >= gx0[:, None]) & (idx[None, :] < gx1[:, None])
    rows = (idx[None, :] >= gy0[:, None]) & (idx[None, :] < gy1[:, None])
    return rows[:, :, None] & cols[:, None, :]


def cell_centers(square_boxes: Tensor, n: int) -> tuple[Tensor, Tensor]:
    """Pixel coordinates ``(x, y)``, each ``(N, n, n)``, of the cell centres of the grid over Q."""
    r = (square_boxes[:, 2] - square_boxes[:, 0]) / n
    t = torch.arange(n, device=square_boxes.device, dtype=square_boxes.dtype) + 0.5
    xs = square_boxes[:, 0, None] + r[:, None] * t[None, :]
    ys = square_boxes[:, 1, None] + r[:, None] * t[None, :]
    return xs[:, None, :].expand(-1, n, n), ys[:, :, None].expand(-1, n, n)


def visible_ellipse_targets(ellipses: Tensor, boxes: Tensor, square_boxes: Tensor, n: int) -> Tensor:
    """GT occlusion pattern (Sec. IV-D): the whole GT ellipse rasterised on Q's ``n x n`` cells
    (cell centre inside the ellipse), cropped to the visible region ``boxes`` (cell centre inside
    the box). ``(N, n, n)`` float in {0, 1}. Vectorised over N.
    """
    x, y = cell_centers(square_boxes, n)
    e = ellipses[:, :, None, None]
    dx, dy = x - e[:, 0], y - e[:, 1]
    c, s = torch.cos(e[:, 4]), torch.sin(e[:, 4])
    u = (dx * c + dy * s) / e[:, 2]
    v = (-dx * s + dy * c) / e[:, 3]
    inside_ellipse = u * u + v * v <= 1.0
    bx = boxes[:, :, None, None]
    inside_box = (x >= bx[:, 0]) & (x <= bx[:, 2]) & (y >= bx[:, 1]) & (y <= bx[:, 3])
    return (inside_ellipse & inside_box).to(ellipses.dtype)


class FixedScaleRoIAlign(MultiScaleRoIAlign):
    """torchvision's ``MultiScaleRoIAlign`` with the feature strides fixed when it is built.

    torchvision infers each level's scale from the first batch it sees (feature size over the
    largest image's size, rounded to a power of 2) and keeps it for every later call. With images
    of one size that guess is right; at native scale a small image (a 103 x 67 probe, padded to
    128 x 96) makes it wrong by a factor of 2, and every later image of the process is pooled from
    the wrong place. The strides of a ResNet + FPN are known, so they are set here instead.
    """

    def __init__(self, featmap_names: list[str], output_size: int, sampling_ratio: int, strides: list[int]):
        super().__init__(featmap_names, output_size, sampling_ratio)
        if len(strides) != len(featmap_names) or any(s <= 0 or s & (s - 1) for s in strides):
            raise ValueError(f"need one power-of-2 stride per feature map, got {strides} for {featmap_names}")
        self.scales = [1.0 / s for s in strides]
        self.map_levels = initLevelMapper(int(math.log2(strides[0])), int(math.log2(strides[-1])),
                                          canonical_scale=self.canonical_scale, canonical_level=self.canonical_level)


class SquareRoIAlign(nn.Module):
    """RoIAlign over the extended squares Q at several output sizes (e.g. 14 and 7), with zero
    padding of the cells outside the visible boxes when ``zero_padding``.

    The FPN level is chosen per square by torchvision's level mapper (from the square's size).
    Only the largest size is sampled by RoIAlign, with ``sampling_ratio`` (default 1) samples per
    bin side; a smaller size that divides it is the average pooling of the unpadded large map,
    which *is* RoIAlign at that size with proportionally more samples per bin (RoIAlign averages
    its samples per bin): 14x14 at 1 sample and 7x7 at 2x2 samples (torchvision's usual), for a
    quarter of the cost (RoIAlign's CPU backward is single-threaded and dominated training).
    Each size is then zero-padded on its own grid.

    ``square=False`` is Fig. 7's strategy (a): RoIAlign over the box itself, so a rectangular
    region is resized to the square grid (no padding: the whole grid is the box). The squares
    returned (the reference of the offsets) are the extended squares either way.
    """

    def __init__(self, featmap_names: list[str], output_sizes: tuple[int, ...], zero_padding: bool,
                 strides: list[int], sampling_ratio: int = 1, square: bool = True):
        super().__init__()
        self.square = square
        self.output_sizes = tuple(int(s) for s in output_sizes)
        big = max(self.output_sizes)
        if any(big % s for s in self.output_sizes):
            raise ValueError(f"ellipse RoI sizes must divide the largest one, got {self.output_sizes}")
        self.zero_padding = zero_padding
        self.pool = FixedScaleRoIAlign(featmap_names, big, sampling_ratio, strides)

    def forward(self, features: dict[str, Tensor], boxes: list[Tensor],
                image_shapes: list[tuple[int, int]]) -> tuple[list[Tensor], Tensor]:
        """Features ``(N, C, n, n)`` per output size for the visible boxes (concatenated over
        images), and the squares as boxes ``(N, 4)``."""
        squares = [extended_square_boxes(b) for b in boxes]
        full = self.pool(features, squares if self.square else boxes, image_shapes)
        big = full.shape[-1]
        out = [full if n == big else F.avg_pool2d(full, big // n) for n in self.output_sizes]
        all_boxes = torch.cat(boxes)
        all_squares = torch.cat(squares)
        if self.zero_padding and self.square:
            out = [f * visible_cell_mask(all_boxes, all_squares, n)[:, None].to(f.dtype)
                   for f, n in zip(out, self.output_sizes)]
        return out, all_squares
