"""The COCO+ellipse format (DESIGN.md, "2D training and test sets"): its one reader and validator.

A set is COCO JSON (``images``, ``annotations``, ``categories``) with one extra field per
annotation, ``ellipse: [cx, cy, a, b, theta]`` (the whole object, px and rad), where ``bbox`` is the
*visible* part ``[x, y, w, h]`` (px), ``visibility`` the visible fraction r_o and ``segmentation``
(RLE or polygons, optional) the visible mask. The training reader (:func:`detector.dataset.read_ellipse_coco`),
the metrics (:func:`eval.metrics.parse_ground_truth`) and every command that draws or counts a set
read it through :func:`parse_ellipse_coco`, so a field has one rule and one error message, which
names the file, the entry (``images[3]``, ``annotations[17]``) and the field.

Only numpy and :mod:`quadric_slam` are imported here, so the metrics command does not load torch.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from quadric_slam.ellipse import normalize_ellipses
from quadric_slam.errors import InputError
from quadric_slam.json_fields import json_id, short_repr
from quadric_slam.json_fields import number as json_number


def read_json_file(path: str | os.PathLike, what: str = "") -> Any:
    """The parsed JSON document at ``path``; :class:`InputError` naming the file when it is missing
    ("no such ``what`` file"), unreadable, not UTF-8 or not valid JSON (with the line of the first error)."""
    path = str(path)
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except FileNotFoundError:
        raise InputError(path, None, None, f"no such {what + ' ' if what else ''}file") from None
    except json.JSONDecodeError as e:
        raise InputError(path, None, None, f"not valid JSON ({e.msg} at line {e.lineno})") from None
    except UnicodeDecodeError as e:
        raise InputError(path, None, None, f"not UTF-8 text (byte {e.start}), so not a JSON file") from None
    except (ValueError, RecursionError) as e:  # an integer past Python's 4300-digit limit, nesting too deep
        raise InputError(path, None, None, f"not valid JSON ({str(e).splitlines()[0][:100]})") from None
    except IsADirectoryError:
        raise InputError(path, None, None, "is a folder, not a JSON file") from None
    except OSError as e:
        raise InputError(path, None, None, f"cannot read ({e.strerror})") from None


def ellipse_value(value: Any, file: str, entry: str | None, fld: str = "ellipse") -> np.ndarray:
    """A validated ellipse ``[cx, cy, a, b, theta]`` (px, px, px, px, rad), normalised (``a >= b``,
    theta in (-pi/2, pi/2]) as a float array ``(5,)``: finite numbers and semi-axes > 0."""
    if not isinstance(value, (list, tuple)) or len(value) != 5:
        raise InputError(file, entry, fld, f"must be [cx, cy, a, b, theta], got {short_repr(value)}")
    e = [json_number(v, file, entry, f"{fld}[{k}]") for k, v in enumerate(value)]
    for k in (2, 3):
        if e[k] <= 0:
            raise InputError(file, entry, f"{fld}[{k}]", f"semi-axis must be > 0, got {e[k]!r}")
    return normalize_ellipses(np.array(e))


def _numbers(value: Any, n: int, file: str, entry: str, fld: str) -> list[float]:
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise InputError(file, entry, fld, f"expected a list of {n} numbers, got {short_repr(value)}")
    return [json_number(v, file, entry, f"{fld}[{i}]") for i, v in enumerate(value)]


def _pixels(value: Any, file: str, entry: str, fld: str) -> int:
    """A positive whole number of pixels (``128`` or ``128.0``)."""
    v = json_number(value, file, entry, fld, positive=True)
    if not v.is_integer():
        raise InputError(file, entry, fld, f"must be a whole number of pixels, got {v:g}")
    return int(v)


def _segmentation(seg: Any, file: str, entry: str, width: int | None, height: int | None):
    """A visible mask as COCO RLE ``{size: [h, w], counts}`` or polygons; None when absent or empty."""
    if seg is None or seg == [] or seg == {}:
        return None
    if isinstance(seg, list):  # polygons
        if not all(isinstance(p, list) and len(p) >= 6 and len(p) % 2 == 0 for p in seg):
            raise InputError(file, entry, "segmentation", "polygons must be lists of >= 3 (x, y) pairs")
        return seg
    if not isinstance(seg, dict) or "counts" not in seg or "size" not in seg:
        raise InputError(file, entry, "segmentation", "expected COCO RLE {size, counts} or polygons")
    size = seg["size"]
    if width is not None and height is not None and not (
            isinstance(size, list) and len(size) == 2 and list(size) == [height, width]):
        raise InputError(file, entry, "segmentation.size",
                         f"expected [{height}, {width}] (the image's [h, w]), got {short_repr(size)}")
    if not isinstance(seg["counts"], (str, list)):
        raise InputError(file, entry, "segmentation.counts", "expected an RLE string or a list of run lengths")
    return seg


@dataclass
class CocoImage:
    """One validated ``images[index]`` entry (``file_name``, ``width``, ``height`` None where not given)."""

    index: int
    id: int | str
    file_name: str | None
    width: int | None  # px
    height: int | None  # px
    raw: dict


@dataclass
class CocoAnnotation:
    """One validated ``annotations[index]`` entry; ``raw`` keeps extra fields (e.g. ``object_id``)."""

    index: int
    id: Any  # the annotation's ``id``, or its index where it has none
    image_id: int | str
    bbox: list[float] | None  # visible part [x, y, w, h] px
    ellipse: np.ndarray | None  # (5,) whole object, normalised (px, rad)
    visibility: float  # r_o in [0, 1], NaN where not given
    segmentation: Any  # COCO RLE / polygons, or None
    category_id: int | str | None
    iscrowd: bool
    raw: dict


@dataclass
class EllipseCocoSet:
    """A validated COCO+ellipse set, images and annotations in file order."""

    source: str  # the file (or name) the errors are reported against
    images: list[CocoImage]
    annotations: list[CocoAnnotation]
    category_ids: list  # ids of ``categories`` in file order
    data: dict = field(repr=False)  # the parsed document

    def by_image(self) -> dict:
        """image id -> its annotations, in file order (every image present, possibly with none)."""
        out: dict = {im.id: [] for im in self.images}
        for a in self.annotations:
            out[a.image_id].append(a)
        return out

    def subset(self, max_images: int | None) -> "EllipseCocoSet":
        """The first ``max_images`` images and their annotations (the whole set when None)."""
        if max_images is None:
            return self
        images = self.images[:max_images]
        ids = {im.id for im in images}
        anns = [a for a in self.annotations if a.image_id in ids]
        data = {**self.data, "images": [im.raw for im in images], "annotations": [a.raw for a in anns]}
        return EllipseCocoSet(self.source, images, anns, self.category_ids, data)


def _parse_image(im: Any, i: int, file: str, root: Path, need_images: bool) -> CocoImage:
    entry = f"images[{i}]"
    if not isinstance(im, dict):
        raise InputError(file, entry, None, "must be an object")
    for key in ("id", "file_name", "width", "height") if need_images else ("id",):
        if key not in im:
            raise InputError(file, entry, key, "missing")
    iid = json_id(im["id"], file, entry, "id")
    name = im.get("file_name")
    if name is not None or "file_name" in im:
        if not isinstance(name, str):
            raise InputError(file, entry, "file_name", f"must be a string, got {short_repr(name)}")
        if need_images and (not name or Path(name).is_absolute() or ".." in Path(name).parts):
            raise InputError(file, entry, "file_name", f"expected a relative path inside {root}, got {name!r}")
    w = h = None
    if "width" in im or "height" in im:
        w = _pixels(im.get("width"), file, entry, "width")
        h = _pixels(im.get("height"), file, entry, "height")
    return CocoImage(i, iid, name, w, h, im)


def _parse_annotation(ann: Any, j: int, file: str, images: dict, require_bbox: bool,
                      require_ellipse: bool) -> CocoAnnotation:
    entry = f"annotations[{j}]"
    if not isinstance(ann, dict):
        raise InputError(file, entry, None, "must be an object")
    required = ("image_id",) + (("bbox",) if require_bbox else ()) + (("ellipse",) if require_ellipse else ())
    for key in required:
        if key not in ann:
            raise InputError(file, entry, key, "missing")
    iid = json_id(ann["image_id"], file, entry, "image_id")
    if iid not in images:
        raise InputError(file, entry, "image_id", f"unknown image id {iid!r} (no images[].id has it)")
    im = images[iid]
    bbox = None
    if "bbox" in ann:
        bbox = _numbers(ann["bbox"], 4, file, entry, "bbox")
        if bbox[2] <= 0 or bbox[3] <= 0:
            raise InputError(file, entry, "bbox", f"width and height must be positive, got {short_repr(ann['bbox'])}")
    ellipse = ellipse_value(ann["ellipse"], file, entry) if "ellipse" in ann else None
    vis = json_number(ann["visibility"], file, entry, "visibility") if "visibility" in ann else math.nan
    if not math.isnan(vis) and not 0.0 <= vis <= 1.0:
        raise InputError(file, entry, "visibility", f"expected a fraction in [0, 1], got {vis}")
    seg = _segmentation(ann.get("segmentation"), file, entry, im.width, im.height)
    cat = json_id(ann["category_id"], file, entry, "category_id") if "category_id" in ann else None
    crowd = ann.get("iscrowd", 0)
    if crowd not in (0, 1, True, False):
        raise InputError(file, entry, "iscrowd", f"must be 0 or 1, got {short_repr(crowd)}")
    return CocoAnnotation(j, ann.get("id", j), iid, bbox, ellipse, vis, seg, cat, bool(crowd), ann)


def parse_ellipse_coco(data: Any, source: str = "SET.json", *, need_images: bool = False,
                       require_bbox: bool = False, require_ellipse: bool = True) -> EllipseCocoSet:
    """Validate a parsed COCO+ellipse document; :class:`InputError` naming ``source``, entry and field.

    Every field present is checked by one rule (ids: integers or strings, unique; ``width`` /
    ``height``: positive whole pixels; ``bbox``: 4 numbers, positive size; ``ellipse``: 5 finite
    numbers, semi-axes > 0; ``visibility`` in [0, 1]; ``segmentation`` RLE of the image's size or
    polygons; ``iscrowd`` 0 or 1). What must be present depends on the use: ``need_images`` (the
    images will be read) requires each image's ``file_name`` (a relative path inside the set's
    folder), ``width`` and ``height``; ``require_bbox`` each annotation's ``bbox``;
    ``require_ellipse`` (False for box-only sets such as Pear640) each annotation's ``ellipse``.
    """
    file = str(source)
    if not isinstance(data, dict):
        raise InputError(file, None, None, "must be a COCO object with images and annotations")
    for key in ("images", "annotations"):
        if not isinstance(data.get(key), list):
            raise InputError(file, None, key, "missing or not a list")
    root = Path(file).parent
    images: list[CocoImage] = []
    by_id: dict = {}
    for i, im in enumerate(data["images"]):
        image = _parse_image(im, i, file, root, need_images)
        if image.id in by_id:
            raise InputError(file, f"images[{i}]", "id", f"duplicate image id {image.id!r}")
        by_id[image.id] = image
        images.append(image)
    cats = data.get("categories", [])
    cat_ids = []
    if isinstance(cats, list):
        for i, c in enumerate(cats):
            if isinstance(c, dict) and "id" in c:
                cat_ids.append(json_id(c["id"], file, f"categories[{i}]", "id"))
    anns = [_parse_annotation(a, j, file, by_id, require_bbox, require_ellipse)
            for j, a in enumerate(data["annotations"])]
    return EllipseCocoSet(file, images, anns, cat_ids, data)


def read_ellipse_coco_set(path: str | os.PathLike, **requirements: bool) -> EllipseCocoSet:
    """Read and validate the COCO+ellipse set file at ``path`` (``requirements`` as :func:`parse_ellipse_coco`)."""
    return parse_ellipse_coco(read_json_file(path, "annotations"), str(path), **requirements)
