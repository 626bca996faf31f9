"""Reader of the 2D training / test sets: COCO JSON plus one ``ellipse`` per annotation.

Format (DESIGN.md): ``images`` (``id``, ``file_name`` relative to the folder of
the annotations file, or to its ``images/`` subfolder as in ``../shared/data/real``, ``width``,
``height``), ``annotations`` (``image_id``,
``bbox`` = the *visible* part ``[x, y, w, h]``, ``ellipse`` = the whole object
``[cx, cy, a, b, theta]``, optional ``visibility`` r_o and ``segmentation``
= the visible mask as COCO RLE, compressed or not, or polygons), ``categories``.
Every object is of the one foreground class (label 1). Images without
annotations are allowed (pure background).

Boxes are converted to ``[x0, y0, x1, y1] = [x, y, x + w, y + h]`` pixels.
Ellipses are normalised (``a >= b``, theta wrapped). The file is read and
validated by :mod:`detector.coco_format` (the one reader of the format): a
malformed file raises :class:`quadric_slam.errors.InputError` naming the file,
the entry (``images[3]``, ``annotations[17]``) and the field.

:class:`EllipseDetectionDataset` turns records into model inputs: an image
tensor ``(3, H, W)`` float in ``[0, 1]`` resized so its longer side is
``image_size``, and a target dict (``boxes`` (N, 4) float32 visible boxes,
``labels`` (N,) int64 ones, ``ellipses`` (N, 5) float32), optionally with the
random augmentation of :mod:`detector.augment`. Decoded images are cached in
memory as uint8 (128 x 128 x 3 = 48 KiB each), so PNGs are decoded once.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from quadric_slam.errors import InputError

from .augment import AugmentParams, Sample, augment_sample
from .coco_format import EllipseCocoSet, read_ellipse_coco_set
from .image_io import read_image_rgb


#: ellipses with (a - b) <= CIRCLE_RTOL * a are circles: their angle is undefined (ACFR apples)
CIRCLE_RTOL = 1e-6


@dataclass
class ImageRecord:
    """One image of a set and its objects (pixels, radians)."""

    image_id: int | str
    file_name: str
    path: Path
    width: int
    height: int
    boxes: np.ndarray  # (N, 4) visible boxes [x0, y0, x1, y1]
    ellipses: np.ndarray  # (N, 5) whole objects
    visibility: np.ndarray  # (N,) visible fraction r_o (NaN where not given)
    segmentations: list = field(default_factory=list)  # per object: COCO segmentation or None
    annotation_ids: list = field(default_factory=list)

    @property
    def ellipse_known(self) -> np.ndarray:
        """(N,) bool: the object has a whole-object ellipse (False for box-only annotations)."""
        return np.isfinite(self.ellipses).all(axis=1)

    @property
    def angle_known(self) -> np.ndarray:
        """(N,) bool: the ellipse has a defined orientation (False for circles, a == b, and box-only)."""
        e = self.ellipses
        with np.errstate(invalid="ignore"):
            return self.ellipse_known & (e[:, 2] - e[:, 3] > CIRCLE_RTOL * e[:, 2])

    @property
    def has_masks(self) -> bool:
        return len(self.segmentations) > 0 and all(s is not None for s in self.segmentations)

    def decode_masks(self) -> np.ndarray | None:
        """Visible masks ``(N, H, W)`` bool from the segmentations, or None when any is missing."""
        if not self.has_masks:
            return None
        from pycocotools import mask as mask_utils

        rles = []
        for seg in self.segmentations:
            if isinstance(seg, list) or isinstance(seg.get("counts"), list):
                r = mask_utils.frPyObjects(seg, self.height, self.width)
                rles.append(mask_utils.merge(r) if isinstance(r, list) else r)
            else:
                rle = dict(seg)
                if isinstance(rle["counts"], str):
                    rle["counts"] = rle["counts"].encode("ascii")
                rles.append(rle)
        return np.moveaxis(mask_utils.decode(rles), -1, 0).astype(bool)  # (H, W, N) -> (N, H, W)


def read_ellipse_coco(annotations_path: str | Path, check_images: bool = True,
                      require_ellipse: bool = True) -> list[ImageRecord]:
    """Read and validate a COCO+ellipse annotations file; records in the file's image order.

    The file is read and validated by :func:`detector.coco_format.parse_ellipse_coco` (every image
    with ``file_name``, ``width`` and ``height``, every annotation with ``bbox``). ``check_images``
    also checks that every image file exists. With ``require_ellipse=False`` an annotation may lack
    ``ellipse`` (a box-only set such as Pear640): its ellipse row is NaN
    (:attr:`ImageRecord.ellipse_known` is False there). Raises :class:`InputError`.
    """
    coco = read_ellipse_coco_set(annotations_path, need_images=True, require_bbox=True,
                                 require_ellipse=require_ellipse)
    return records_from_set(coco, check_images)


def records_from_set(coco: EllipseCocoSet, check_images: bool = True) -> list[ImageRecord]:
    """The image records of a set validated with ``need_images`` and ``require_bbox``: boxes as
    ``[x0, y0, x1, y1] = [x, y, x + w, y + h]`` px, ellipses normalised (NaN rows where absent).

    ``file_name`` is relative to the set's folder, or to its ``images/`` subfolder (as in
    ``../shared/data/real``). ``check_images``: :class:`InputError` for an image file not found.
    """
    root = Path(coco.source).parent
    records: list[ImageRecord] = []
    per_image = coco.by_image()
    for im in coco.images:
        ipath = root / im.file_name
        if not ipath.is_file() and (root / "images" / im.file_name).is_file():
            ipath = root / "images" / im.file_name  # the real-photo sets name files relative to images/
        if check_images and not ipath.is_file():
            raise InputError(coco.source, f"images[{im.index}]", "file_name", f"image file not found: {ipath}")
        rec = ImageRecord(im.id, im.file_name, ipath, im.width, im.height,
                          np.zeros((0, 4)), np.zeros((0, 5)), np.zeros(0), [], [])
        anns = per_image[im.id]
        if anns:
            rec.boxes = np.array([[x, y, x + w, y + h] for x, y, w, h in (a.bbox for a in anns)], float)
            rec.ellipses = np.array([np.full(5, np.nan) if a.ellipse is None else a.ellipse for a in anns], float)
            rec.visibility = np.array([a.visibility for a in anns], float)
            rec.segmentations = [a.segmentation for a in anns]
            rec.annotation_ids = [a.id for a in anns]
        records.append(rec)
    return records


def image_to_tensor(image: np.ndarray) -> torch.Tensor:
    """``(H, W, 3)`` uint8 -> ``(3, H, W)`` float32 in ``[0, 1]``."""
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float().div_(255.0)


class EllipseDetectionDataset(torch.utils.data.Dataset):
    """Model inputs from a COCO+ellipse set; ``dataset[i]`` is the un-augmented sample.

    ``sample(i, epoch)`` gives the augmented sample whose randomness is seeded by
    ``(seed, epoch, i)`` alone (so any worker, order or resume reproduces it).
    """

    def __init__(self, annotations_path: str | Path, image_size: int = 128,
                 augment: AugmentParams | None = None, seed: int = 0, cache_images: bool = True,
                 records: list[ImageRecord] | None = None):
        self.annotations_path = Path(annotations_path)
        self.records = records if records is not None else read_ellipse_coco(self.annotations_path)
        self.image_size = int(image_size)
        self.augment = augment
        self.seed = int(seed)
        self.cache_images = cache_images
        self._cache: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.records)

    def image(self, i: int) -> np.ndarray:
        """The decoded uint8 RGB image of record ``i`` (cached)."""
        img = self._cache.get(i)
        if img is None:
            rec = self.records[i]
            img = read_image_rgb(rec.path)
            if img.shape[:2] != (rec.height, rec.width):
                raise InputError(str(self.annotations_path), f"images[{i}]", "width/height",
                                 f"{rec.file_name} is {img.shape[1]}x{img.shape[0]}, "
                                 f"the file says {rec.width}x{rec.height}")
            if self.cache_images:
                self._cache[i] = img
        return img

    def raw_sample(self, i: int) -> Sample:
        rec = self.records[i]
        return Sample(self.image(i), rec.boxes, rec.ellipses, rec.decode_masks())

    def sample(self, i: int, epoch: int = 0, augment: bool = True) -> tuple[torch.Tensor, dict]:
        """Image tensor and target of record ``i``, augmented when ``augment`` and the dataset has params."""
        rng = np.random.default_rng([self.seed, int(epoch), int(i)])
        params = self.augment if augment else None
        raw = self.raw_sample(i)
        if params is None and raw.masks is not None:
            raw.masks = None  # un-augmented: the annotated boxes are kept (only resized)
        out, _ = augment_sample(raw, rng, self.image_size, params)
        return image_to_tensor(out.image), make_target(out.boxes, out.ellipses)

    def __getitem__(self, i: int) -> tuple[torch.Tensor, dict]:
        return self.sample(i, 0, augment=False)


def make_target(boxes: np.ndarray, ellipses: np.ndarray) -> dict:
    """The model's target dict: ``boxes`` (N, 4) float32, ``labels`` (N,) int64 ones, ``ellipses`` (N, 5)."""
    n = len(boxes)
    return {
        "boxes": torch.as_tensor(np.asarray(boxes, np.float32).reshape(n, 4)),
        "labels": torch.ones(n, dtype=torch.int64),
        "ellipses": torch.as_tensor(np.asarray(ellipses, np.float32).reshape(n, 5)),
    }
