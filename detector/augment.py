"""On-the-fly geometric augmentation (Sec. V-B: "flipping, shifting, and rotation at random").

Every augmentation of one sample is a single 2D affine map ``x' = A x`` (``A`` is
2x3, pixels in the OpenCV convention: pixel centres at integer coordinates). The
map is the composition of, in order: the resize to the model's input size, a
horizontal flip, a rotation by an arbitrary angle about the output image's
centre, and a shift (translation). The image is warped once with
``cv2.warpAffine`` (bilinear, constant border fill), so there is a single
interpolation however many steps were composed.

Annotations follow the same map exactly:

* **Ellipse** (whole object): the image of an ellipse under an affine map is an
  ellipse. With the dual conic ``C*`` (DESIGN.md) and ``H = [[L, t], [0, 1]]``
  the transformed dual conic is ``H C* H^T`` (equivalently, centre ``L c + t``
  and shape matrix ``L M L^T``); it is read back with
  :func:`quadric_slam.ellipse.dual_conic_to_ellipse`. No approximation.
* **Visible box**: when the visible mask (COCO RLE ``segmentation``) is given it
  is warped with nearest-neighbour sampling and the box is recomputed from the
  warped mask (exact up to the pixel grid). Without a mask the box is the
  axis-aligned box of the transformed box corners, clipped to the image; under a
  rotation this box is larger than the true visible box (it is exact for flips,
  shifts and resizes).
* Objects whose visible part (mask pixels, or clipped box area) keeps less than
  ``min_visible_fraction`` of its area before the shift/rotation, or fewer than
  ``min_visible_pixels`` pixels, are dropped; the whole-object ellipse may leave
  the image (objects are allowed to be truncated).

Randomness comes from a ``numpy.random.Generator`` passed in, so a sample's
augmentation is a pure function of its seed (the training loop seeds it from
``(seed, epoch, index)``, which makes resumed runs exact).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from quadric_slam.ellipse import dual_conic_to_ellipse, ellipse_to_dual_conic


@dataclass(frozen=True)
class AugmentParams:
    """Ranges of the random augmentation (probabilities in [0, 1], pixels, degrees)."""

    flip_prob: float = 0.5  # probability of a horizontal flip
    rotation_prob: float = 0.5  # probability of a rotation
    max_rotation_deg: float = 180.0  # rotation angle uniform in [-max, max] degrees
    max_shift_frac: float = 0.1  # shift uniform in [-f, f] * (output width, height) pixels
    fill: int = 0  # border fill value (all channels), 0..255
    min_visible_fraction: float = 0.25  # drop objects keeping less of their visible area
    min_visible_pixels: int = 4  # ... or fewer visible pixels than this


@dataclass
class Sample:
    """One image and its annotations in numpy form (pixels, radians).

    ``image`` (H, W, 3) uint8 RGB; ``boxes`` (N, 4) visible boxes ``[x0, y0, x1, y1]``;
    ``ellipses`` (N, 5) whole objects; ``masks`` (N, H, W) bool visible masks or None.
    """

    image: np.ndarray
    boxes: np.ndarray
    ellipses: np.ndarray
    masks: np.ndarray | None = None
    angle_known: np.ndarray | None = None  # (N,) bool: orientation defined (False for circles); None = all


def transform_known_ellipses(ellipses: np.ndarray, a: np.ndarray) -> np.ndarray:
    """:func:`transform_ellipses` on the finite rows; NaN rows (box-only objects) stay NaN."""
    e = np.asarray(ellipses, float).reshape(-1, 5)
    ok = np.isfinite(e).all(axis=1)
    if ok.all():
        return transform_ellipses(e, a)
    out = np.full_like(e, np.nan)
    out[ok] = transform_ellipses(e[ok], a)
    return out


# ----------------------------------------------------------------------------- affine maps


def _h(a: np.ndarray) -> np.ndarray:
    """2x3 affine -> 3x3 homogeneous matrix."""
    return np.vstack([np.asarray(a, float).reshape(2, 3), [0.0, 0.0, 1.0]])


def compose_affine(*maps: np.ndarray) -> np.ndarray:
    """``compose_affine(A1, A2, ...)`` applies ``A1`` first, then ``A2`` ...; returns 2x3."""
    out = np.eye(3)
    for a in maps:
        out = _h(a) @ out
    return out[:2]


def invert_affine(a: np.ndarray) -> np.ndarray:
    """Inverse of a 2x3 affine map."""
    return np.linalg.inv(_h(a))[:2]


def resize_affine(src_w: int, src_h: int, dst_w: int, dst_h: int) -> np.ndarray:
    """The map of ``cv2.resize`` from a ``src`` to a ``dst`` image (pixel centres at integers).

    ``u' = (u + 0.5) * sx - 0.5`` with ``sx = dst_w / src_w`` (same for v).
    """
    sx, sy = dst_w / src_w, dst_h / src_h
    return np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5]])


def hflip_affine(width: int) -> np.ndarray:
    """Horizontal flip of a ``width``-pixel-wide image: ``u' = width - 1 - u``."""
    return np.array([[-1.0, 0.0, width - 1.0], [0.0, 1.0, 0.0]])


def rotation_affine(angle_rad: float, width: int, height: int) -> np.ndarray:
    """Rotation by ``angle_rad`` about the image centre ``((w-1)/2, (h-1)/2)``, positive from +u toward +v."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    cu, cv = (width - 1) / 2.0, (height - 1) / 2.0
    rot = np.array([[c, -s], [s, c]])
    t = np.array([cu, cv]) - rot @ np.array([cu, cv])
    return np.hstack([rot, t[:, None]])


def shift_affine(du: float, dv: float) -> np.ndarray:
    return np.array([[1.0, 0.0, du], [0.0, 1.0, dv]])


def output_size(width: int, height: int, image_size: int) -> tuple[int, int]:
    """Model input size ``(w, h)``: the longer side becomes ``image_size`` (aspect kept, rounded)."""
    s = image_size / max(width, height)
    return max(1, int(round(width * s))), max(1, int(round(height * s)))


def random_affine(rng: np.random.Generator, src_w: int, src_h: int, dst_w: int, dst_h: int,
                  params: AugmentParams | None) -> np.ndarray:
    """Resize ``src -> dst`` then (when ``params`` is given) random flip, rotation and shift."""
    maps = [resize_affine(src_w, src_h, dst_w, dst_h)]
    if params is not None:
        # draw every random number unconditionally so the stream does not depend on the outcomes
        flip, rot, angle, su, sv = rng.random(5)
        if flip < params.flip_prob:
            maps.append(hflip_affine(dst_w))
        if rot < params.rotation_prob and params.max_rotation_deg > 0:
            maps.append(rotation_affine(np.deg2rad((2 * angle - 1) * params.max_rotation_deg), dst_w, dst_h))
        if params.max_shift_frac > 0:
            maps.append(shift_affine((2 * su - 1) * params.max_shift_frac * dst_w,
                                     (2 * sv - 1) * params.max_shift_frac * dst_h))
    return compose_affine(*maps)


# ----------------------------------------------------------------------------- annotations under a map


def transform_ellipses(ellipses: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Exact image of ellipses ``(N, 5)`` under the affine map ``a`` (2x3): ``C*' = H C* H^T``."""
    e = np.asarray(ellipses, float).reshape(-1, 5)
    if len(e) == 0:
        return e.copy()
    h = _h(a)
    dual = np.einsum("ij,njk,lk->nil", h, ellipse_to_dual_conic(e), h)
    return dual_conic_to_ellipse(dual)


def transform_box_corners(boxes: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Axis-aligned boxes ``(N, 4)`` of the four transformed corners of each box ``[x0, y0, x1, y1]``."""
    b = np.asarray(boxes, float).reshape(-1, 4)
    corners = np.stack([b[:, [0, 1]], b[:, [2, 1]], b[:, [2, 3]], b[:, [0, 3]]], axis=1)  # (N, 4, 2)
    a = np.asarray(a, float)
    p = corners @ a[:, :2].T + a[:, 2]
    return np.concatenate([p.min(axis=1), p.max(axis=1)], axis=1)


def boxes_from_masks(masks: np.ndarray) -> np.ndarray:
    """Visible boxes ``[x0, y0, x1, y1]`` of masks ``(N, H, W)``: the outer edges of the extreme pixels.

    A pixel ``(u, v)`` covers ``[u - 0.5, u + 0.5] x [v - 0.5, v + 0.5]`` (centres at integers),
    so a box is ``[min_u - 0.5, min_v - 0.5, max_u + 0.5, max_v + 0.5]``; empty masks give zeros.
    """
    m = np.asarray(masks, bool)
    n, hgt, wid = m.shape
    cols, rows = m.any(axis=1), m.any(axis=2)  # (N, W), (N, H)
    has = cols.any(axis=1)
    u0 = np.argmax(cols, axis=1)
    u1 = wid - 1 - np.argmax(cols[:, ::-1], axis=1)
    v0 = np.argmax(rows, axis=1)
    v1 = hgt - 1 - np.argmax(rows[:, ::-1], axis=1)
    out = np.stack([u0 - 0.5, v0 - 0.5, u1 + 0.5, v1 + 0.5], axis=1).astype(float)
    out[~has] = 0.0
    return out


def clip_boxes(boxes: np.ndarray, width: int, height: int) -> np.ndarray:
    """Clip boxes to the image's extent ``[-0.5, w - 0.5] x [-0.5, h - 0.5]``."""
    b = np.array(boxes, float, copy=True).reshape(-1, 4)
    b[:, [0, 2]] = b[:, [0, 2]].clip(-0.5, width - 0.5)
    b[:, [1, 3]] = b[:, [1, 3]].clip(-0.5, height - 0.5)
    return b


def _warp_masks(masks: np.ndarray, a: np.ndarray, dst_w: int, dst_h: int) -> np.ndarray:
    """Warp bool masks ``(N, H, W)`` with nearest-neighbour sampling, 4 channels per cv2 call."""
    n = len(masks)
    out = np.zeros((n, dst_h, dst_w), bool)
    stack = np.ascontiguousarray(np.moveaxis(masks.astype(np.uint8), 0, -1))  # (H, W, N)
    for k in range(0, n, 4):
        part = np.ascontiguousarray(stack[..., k:k + 4])
        w = cv2.warpAffine(part, a.astype(np.float64), (dst_w, dst_h), flags=cv2.INTER_NEAREST,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        out[k:k + 4] = np.moveaxis(w.reshape(dst_h, dst_w, -1), -1, 0) > 0
    return out


def apply_affine(sample: Sample, a: np.ndarray, dst_w: int, dst_h: int,
                 params: AugmentParams | None = None) -> Sample:
    """Warp a sample by the affine map ``a`` into a ``dst_w x dst_h`` image; drop lost objects.

    Visibility is judged against the sample's own visible area scaled by ``|det A|``
    (so the resize part of ``a`` does not count as loss).
    """
    p = params or AugmentParams()
    a = np.asarray(a, float)
    src_h, src_w = sample.image.shape[:2]
    identity = (src_w, src_h) == (dst_w, dst_h) and np.allclose(a, [[1, 0, 0], [0, 1, 0]])
    if identity:
        image = sample.image.copy()
    else:
        image = cv2.warpAffine(sample.image, a, (dst_w, dst_h), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=(p.fill,) * 3)
    ellipses = transform_known_ellipses(sample.ellipses, a)
    det = abs(np.linalg.det(a[:, :2]))
    if sample.masks is not None and len(sample.ellipses):
        masks = sample.masks.copy() if identity else _warp_masks(sample.masks, a, dst_w, dst_h)
        before = sample.masks.reshape(len(sample.masks), -1).sum(axis=1) * det
        after = masks.reshape(len(masks), -1).sum(axis=1)
        boxes = boxes_from_masks(masks)
    else:
        masks = None
        b = np.asarray(sample.boxes, float).reshape(-1, 4)
        before = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]) * det
        boxes = clip_boxes(transform_box_corners(b, a), dst_w, dst_h)
        after = (boxes[:, 2] - boxes[:, 0]).clip(0) * (boxes[:, 3] - boxes[:, 1]).clip(0)
    keep = (after >= p.min_visible_pixels) & (after >= p.min_visible_fraction * before)
    return Sample(image=image, boxes=boxes[keep], ellipses=ellipses[keep],
                  masks=None if masks is None else masks[keep],
                  angle_known=None if sample.angle_known is None else np.asarray(sample.angle_known, bool)[keep])


def augment_sample(sample: Sample, rng: np.random.Generator, image_size: int,
                   params: AugmentParams | None) -> tuple[Sample, np.ndarray]:
    """Resize to the model input size and (when ``params`` is given) augment; returns the sample and ``A``."""
    src_h, src_w = sample.image.shape[:2]
    dst_w, dst_h = output_size(src_w, src_h, image_size)
    a = random_affine(rng, src_w, src_h, dst_w, dst_h, params)
    return apply_affine(sample, a, dst_w, dst_h, params), a
