"""FDDB (Jain & Learned-Miller 2010): reader, COCO+ellipse conversion, 10-fold cross-validation.

``python -m eval fddb-cv --fddb-root DIR --folds-dir DIR --out DIR --config CONFIG.json``
reproduces the paper's Table FDDB: for each fold k, train on the other nine
folds and evaluate on fold k; per fold AP*^Theta and MR*^Theta (ellipse IoU
0.75; angle error 10 deg down to 2 deg in steps of 2 deg) and their average.

**The FDDB files** (``FDDB-folds/``): ``FDDB-fold-XX.txt`` lists the fold's
images, one name per line (``2002/08/11/big/img_591``, relative to the folder
of the original pictures, without ``.jpg``); ``FDDB-fold-XX-ellipseList.txt``
holds, per image, its name, the number of faces, then one line per face
``major_axis_radius minor_axis_radius angle center_x center_y 1``.

**Angle convention.** FDDB's own evaluation code (``EllipsesSingleImage::read``
and ``EllipseR::display``) turns ``angle`` (radians) into OpenCV's drawing angle
``180 - (pi - angle) * 180 / pi = degrees(angle)`` and draws
``cvEllipse(center, (major, minor), degrees(angle))``; OpenCV puts the first
axis along ``(cos phi, sin phi)`` in image coordinates (``u`` right, ``v``
down). So the major axis points along ``(cos angle, sin angle)``, the angle
from +u toward +v, which is our ``theta`` (DESIGN.md) unchanged:

    (cx, cy, a, b, theta) = (center_x, center_y, major_axis_radius, minor_axis_radius, angle)

normalised (``a >= b``, ``theta`` wrapped into ``(-pi/2, pi/2]``). The centre
is in OpenCV's pixel convention (pixel centres at integers), like ours. The
test fixture draws its faces with ``cv2.ellipse`` exactly as FDDB's code does
and checks the converted ellipses cover them.

**The converted sets** (``OUT/data/``): every image is written once as PNG,
resized so its longer side is the model's ``image_size`` (aspect kept; the
paper uses 256 px for faces), with the ellipses mapped exactly
(``detector.augment``); ``fold-XX.json`` per fold and ``train-except-XX.json``
(the other nine) in the COCO+ellipse format. FDDB has no visible boxes: each
face is entirely "visible" (visibility 1), its ``segmentation`` is the whole
ellipse rasterised and cut at the image border, and ``bbox`` is that mask's box
(the ellipse's box clipped to the image, at pixel resolution; the
``eval.coco_io`` convention). Faces with no pixel inside the image are left out
(and counted in ``data/conversion.json``).

**Outputs** (``OUT/``): ``runs/fold-XX/`` (the training run of
:func:`detector.train.train`: log, checkpoint, ``model.safetensors``),
``folds/fold-XX/predictions.json`` (COCO results with ``ellipse``, usable with
``python -m eval metrics``) and ``metrics.json`` (the full metric dict),
``fddb_cv.json`` and ``fddb_cv.md`` (the table), ``cv_config.json`` (the
training config; a rerun with another config into the same folder is refused).
A rerun skips finished work: converted data (same image size), finished folds
(``metrics.json``), and resumes an interrupted training from its checkpoint.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np

from detector.augment import output_size, resize_affine, transform_ellipses
from quadric_slam.detection_metrics import ImageDetections, detection_metrics, threshold_range
from quadric_slam.ellipse import normalize_ellipses, wrap_angle_half_pi
from quadric_slam.errors import GeometryError, InputError, run_command
from quadric_slam.scene_io import atomic_write_json, atomic_write_text

from .coco_io import CATEGORY, encode_rle, rasterized_ellipse_masks, visible_box, write_png_atomic

N_FOLDS = 10
IMAGE_SUFFIX = ".jpg"
#: Table FDDB: AP^Theta and MR^Theta over angle errors 10:2:2 deg at ellipse IoU 0.75.
FDDB_DEFAULT_IOU = 0.75
FDDB_ANGLES_DEG = (10.0, 2.0, 2.0)
FDDB_IOU_RANGE = (0.75, 0.95, 0.05)
TABLE_KEYS = ("AP_theta_star", "MR_theta_star")
FACE_FIELDS = ("major_axis_radius", "minor_axis_radius", "angle", "center_x", "center_y")


# ----------------------------------------------------------------------------- the FDDB files


@dataclass(frozen=True)
class FddbImage:
    """One image of an ellipse list: its name and faces ``(N, 5)`` as our ellipses (pixels, radians)."""

    name: str
    ellipses: np.ndarray
    line: int = 0  # line of the name in its file (1-based), for messages


def fold_image_list_path(folds_dir: str | Path, fold: int) -> Path:
    return Path(folds_dir) / f"FDDB-fold-{fold:02d}.txt"


def fold_ellipse_list_path(folds_dir: str | Path, fold: int) -> Path:
    return Path(folds_dir) / f"FDDB-fold-{fold:02d}-ellipseList.txt"


def fddb_to_ellipses(values: np.ndarray) -> np.ndarray:
    """FDDB faces ``(N, 5)`` ``[major_r, minor_r, angle, center_x, center_y]`` -> ``(N, 5)`` ``(cx, cy, a, b, theta)``.

    The angle is kept as it is (see the module docstring: FDDB's angle runs from +u
    toward +v, as ours); the result is normalised. Raises GeometryError for a non-positive radius.
    """
    v = np.asarray(values, float).reshape(-1, 5)
    return normalize_ellipses(np.stack([v[:, 3], v[:, 4], v[:, 0], v[:, 1], v[:, 2]], axis=1))


def ellipses_to_fddb(ellipses: np.ndarray) -> np.ndarray:
    """Our ellipses ``(N, 5)`` -> FDDB ``[major_r, minor_r, angle, center_x, center_y]`` (angle in (-pi/2, pi/2])."""
    e = normalize_ellipses(np.asarray(ellipses, float).reshape(-1, 5))
    return np.stack([e[:, 2], e[:, 3], wrap_angle_half_pi(e[:, 4]), e[:, 0], e[:, 1]], axis=1)


def _read_lines(path: Path) -> list[str]:
    file = str(path)
    if not path.is_file():
        raise InputError(file, None, None, "no such file")
    try:
        return path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError as exc:
        raise InputError(file, None, None, f"not a text file ({exc})") from None


def _check_name(name: str, file: str, line: int) -> str:
    p = Path(name)
    if p.is_absolute() or ".." in p.parts or not name:
        raise InputError(file, f"line {line}", "image name", f"expected a relative image name, got {name!r}")
    return name


def read_image_list(path: str | Path) -> list[str]:
    """The image names of ``FDDB-fold-XX.txt`` (blank lines ignored)."""
    path = Path(path)
    names = []
    for k, raw in enumerate(_read_lines(path), start=1):
        name = raw.strip()
        if name:
            names.append(_check_name(name, str(path), k))
    return names


def read_ellipse_list(path: str | Path) -> list[FddbImage]:
    """Parse ``FDDB-fold-XX-ellipseList.txt``; raises InputError naming the line and field."""
    path = Path(path)
    file = str(path)
    lines = _read_lines(path)
    out: list[FddbImage] = []
    k = 0

    def next_line() -> tuple[int, str]:
        nonlocal k
        while k < len(lines) and not lines[k].strip():
            k += 1
        if k >= len(lines):
            return 0, ""
        k += 1
        return k, lines[k - 1].strip()

    while True:
        name_line, name = next_line()
        if not name_line:
            break
        _check_name(name, file, name_line)
        count_line, count = next_line()
        if not count_line:
            raise InputError(file, f"line {name_line}", "number of faces", f"missing after image {name!r}")
        try:
            n = int(count)
        except ValueError:
            raise InputError(file, f"line {count_line}", "number of faces",
                             f"expected an integer, got {count!r}") from None
        if n < 0:
            raise InputError(file, f"line {count_line}", "number of faces", f"must be >= 0, got {n}")
        faces = []
        for _ in range(n):
            face_line, text = next_line()
            if not face_line:
                raise InputError(file, f"line {count_line}", "number of faces",
                                 f"{name!r} announces {n} faces but the file ends")
            tokens = text.split()
            if len(tokens) not in (5, 6):
                raise InputError(file, f"line {face_line}", "face",
                                 "expected 'major_axis_radius minor_axis_radius angle center_x center_y 1', "
                                 f"got {len(tokens)} values")
            vals = []
            for fld, tok in zip(FACE_FIELDS, tokens):
                try:
                    x = float(tok)
                except ValueError:
                    raise InputError(file, f"line {face_line}", fld, f"not a number: {tok!r}") from None
                if not math.isfinite(x):
                    raise InputError(file, f"line {face_line}", fld, f"not finite: {tok!r}")
                vals.append(x)
            for fld, x in zip(FACE_FIELDS[:2], vals[:2]):
                if x <= 0:
                    raise InputError(file, f"line {face_line}", fld, f"must be positive, got {x}")
            faces.append(vals)
        ellipses = fddb_to_ellipses(np.array(faces)) if faces else np.zeros((0, 5))
        out.append(FddbImage(name, ellipses, name_line))
    return out


def format_ellipse_list(images: Sequence[FddbImage]) -> str:
    """The FDDB ellipse-list text of ``images`` (the inverse of :func:`read_ellipse_list`)."""
    rows = []
    for im in images:
        rows.append(im.name)
        rows.append(str(len(im.ellipses)))
        for f in ellipses_to_fddb(im.ellipses) if len(im.ellipses) else []:
            rows.append(f"{f[0]:.6f} {f[1]:.6f} {f[2]:.6f} {f[3]:.6f} {f[4]:.6f}  1")
    return "\n".join(rows) + "\n"


def read_fold(folds_dir: str | Path, fold: int) -> list[FddbImage]:
    """Fold ``fold`` (1..10): its images in the order of ``FDDB-fold-XX.txt`` with their faces.

    Every listed image must appear in the ellipse list and vice versa (InputError otherwise).
    """
    list_path = fold_image_list_path(folds_dir, fold)
    ell_path = fold_ellipse_list_path(folds_dir, fold)
    names = read_image_list(list_path)
    images = read_ellipse_list(ell_path)
    by_name: dict[str, FddbImage] = {}
    for im in images:
        if im.name in by_name:
            raise InputError(str(ell_path), f"line {im.line}", "image name", f"{im.name!r} appears twice")
        by_name[im.name] = im
    missing = [n for n in names if n not in by_name]
    if missing:
        raise InputError(str(ell_path), None, "image name", f"no faces listed for {missing[0]!r} (in {list_path.name})")
    extra = sorted(set(by_name) - set(names))
    if extra:
        raise InputError(str(list_path), None, "image name",
                         f"{extra[0]!r} has faces in {ell_path.name} but is not listed")
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise InputError(str(list_path), None, "image name", f"{dup!r} listed twice")
    return [by_name[n] for n in names]


def find_image(fddb_root: str | Path, name: str) -> Path:
    """``ROOT/NAME.jpg`` or ``ROOT/originalPics/NAME.jpg`` (the two usual layouts of FDDB's pictures)."""
    root = Path(fddb_root)
    for candidate in (root / (name + IMAGE_SUFFIX), root / "originalPics" / (name + IMAGE_SUFFIX)):
        if candidate.is_file():
            return candidate
    raise InputError(str(root), name, "image", f"not found as {name + IMAGE_SUFFIX} (nor under originalPics/)")


# ----------------------------------------------------------------------------- conversion to COCO+ellipse


@dataclass
class ConvertedSets:
    """Where :func:`convert_folds` put the data."""

    data_dir: Path
    fold_sets: dict  # fold -> fold-XX.json
    train_sets: dict  # fold -> train-except-XX.json
    n_images: int
    n_faces: int
    n_faces_dropped: int


def _resize(image: np.ndarray, image_size: int) -> tuple[np.ndarray, np.ndarray]:
    """The image resized (longer side ``image_size``, aspect kept) and the 2x3 map of pixel coordinates."""
    h, w = image.shape[:2]
    if image_size <= 0:
        return image, np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    dw, dh = output_size(w, h, image_size)
    if (dw, dh) != (w, h):
        image = cv2.resize(image, (dw, dh), interpolation=cv2.INTER_AREA if dw < w else cv2.INTER_LINEAR)
    return image, resize_affine(w, h, dw, dh)


def face_annotations(ellipses: np.ndarray, width: int, height: int) -> list[dict]:
    """COCO annotations (no ids) of whole, unoccluded faces: mask = the ellipse cut at the border.

    Faces with no pixel centre inside the image are left out.
    """
    out = []
    if len(ellipses) == 0:
        return out
    masks = rasterized_ellipse_masks(ellipses, width, height)
    for e, m in zip(ellipses, masks):
        area = int(m.sum())
        if area == 0:
            continue
        out.append({"category_id": CATEGORY["id"], "iscrowd": 0, "bbox": visible_box(m), "area": area,
                    "segmentation": encode_rle(m), "ellipse": [float(x) for x in e], "visibility": 1.0})
    return out


def _coco(images: list[dict], annotations: list[dict], description: str) -> dict:
    return {"info": {"description": description}, "images": images, "annotations": annotations,
            "categories": [CATEGORY]}


def convert_folds(fddb_root: str | Path, folds_dir: str | Path, data_dir: str | Path, image_size: int,
                  folds: Sequence[int] = tuple(range(1, N_FOLDS + 1)), progress: bool = False) -> ConvertedSets:
    """Convert FDDB folds into COCO+ellipse sets under ``data_dir`` (see the module docstring).

    Image and annotation ids are global (unique across folds), so any union of folds is a valid set.
    Skips the work when ``data_dir/conversion.json`` says the same folds and size were converted.
    """
    data_dir = Path(data_dir)
    folds = [int(f) for f in folds]
    manifest_path = data_dir / "conversion.json"
    wanted = {"image_size": int(image_size), "folds": folds, "fddb_root": str(Path(fddb_root).resolve()),
              "folds_dir": str(Path(folds_dir).resolve())}
    fold_sets = {f: data_dir / f"fold-{f:02d}.json" for f in folds}
    train_sets = {f: data_dir / f"train-except-{f:02d}.json" for f in folds}
    if manifest_path.is_file():
        try:
            done = json.loads(manifest_path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError, UnicodeDecodeError):
            done = {}
        if all(done.get(k) == v for k, v in wanted.items()) and all(p.is_file() for p in
                                                                      [*fold_sets.values(), *train_sets.values()]):
            return ConvertedSets(data_dir, fold_sets, train_sets, done["n_images"], done["n_faces"],
                                 done["n_faces_dropped"])
    per_fold = {f: read_fold(folds_dir, f) for f in folds}  # read (and validate) everything first
    seen: dict[str, int] = {}
    for f, ims in per_fold.items():
        for im in ims:
            if im.name in seen:
                raise InputError(str(fold_image_list_path(folds_dir, f)), None, "image name",
                                 f"{im.name!r} is also in fold {seen[im.name]}")
            seen[im.name] = f
    coco_images: dict[int, list[dict]] = {f: [] for f in folds}
    coco_anns: dict[int, list[dict]] = {f: [] for f in folds}
    n_faces = dropped = 0
    image_id = ann_id = 0
    todo = [(f, im) for f in folds for im in per_fold[f]]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc="convert FDDB", file=sys.stderr, dynamic_ncols=True)
    for f, im in todo:
        src = find_image(fddb_root, im.name)
        bgr = cv2.imread(str(src), cv2.IMREAD_COLOR)
        if bgr is None:
            raise InputError(str(src), None, None, "cannot read the image")
        rgb, amap = _resize(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), image_size)
        h, w = rgb.shape[:2]
        file_name = f"images/{im.name}.png"
        write_png_atomic(data_dir / file_name, rgb)
        try:
            ellipses = transform_ellipses(im.ellipses, amap) if len(im.ellipses) else np.zeros((0, 5))
        except GeometryError as exc:
            raise InputError(str(fold_ellipse_list_path(folds_dir, f)), f"line {im.line}", "face", str(exc)) from None
        anns = face_annotations(ellipses, w, h)
        n_faces += len(im.ellipses)
        dropped += len(im.ellipses) - len(anns)
        image_id += 1
        coco_images[f].append({"id": image_id, "file_name": file_name, "width": int(w), "height": int(h),
                               "fddb_name": im.name, "fddb_fold": f})
        for a in anns:
            ann_id += 1
            coco_anns[f].append({"id": ann_id, "image_id": image_id, **a})
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    for f in folds:
        atomic_write_json(fold_sets[f], _coco(coco_images[f], coco_anns[f], f"FDDB fold {f}"), indent=None)
        others = [g for g in folds if g != f]
        atomic_write_json(train_sets[f], _coco([i for g in others for i in coco_images[g]],
                                               [a for g in others for a in coco_anns[g]],
                                               f"FDDB folds {others} (all but fold {f})"), indent=None)
    atomic_write_json(manifest_path, {**wanted, "n_images": image_id, "n_faces": n_faces, "n_faces_dropped": dropped})
    return ConvertedSets(data_dir, fold_sets, train_sets, image_id, n_faces, dropped)


# ----------------------------------------------------------------------------- evaluation of one fold


def load_detector(weights: str | Path, device: str | None = None):
    """An :class:`detector.inference.EllipseDetector` for any architecture (the weights' config decides)."""
    from detector.inference import EllipseDetector

    return EllipseDetector.load(weights, device)


def fold_metrics(items: Sequence[ImageDetections]) -> dict:
    """The paper's metric dict for FDDB: AP/MR over IoU 0.75:0.95, AP^Theta/MR^Theta over 10:2:2 deg at IoU 0.75."""
    return detection_metrics(items, iou_thresholds=threshold_range(*FDDB_IOU_RANGE),
                             angle_thresholds_deg=threshold_range(*FDDB_ANGLES_DEG), default_iou=FDDB_DEFAULT_IOU)


def evaluate_fold(detector, fold_set: str | Path, batch_size: int = 8) -> tuple[list[dict], dict]:
    """Run ``detector`` on a converted fold; returns (COCO results with ``ellipse``, metrics dict)."""
    from detector.dataset import read_ellipse_coco
    from detector.image_io import read_image_rgb
    from detector.records import prediction_to_coco

    records = read_ellipse_coco(fold_set)
    results: list[dict] = []
    items: list[ImageDetections] = []
    for start in range(0, len(records), 64):
        chunk = records[start:start + 64]
        preds = detector.predict([read_image_rgb(r.path) for r in chunk], batch_size=batch_size)
        for rec, p in zip(chunk, preds):
            items.append(ImageDetections(gt_ellipses=rec.ellipses, pred_ellipses=p["ellipses"],
                                         pred_scores=p["scores"], width=rec.width, height=rec.height,
                                         key=rec.image_id))
            results.extend(prediction_to_coco(p, rec.image_id, CATEGORY["id"]))
    return results, fold_metrics(items)


# ----------------------------------------------------------------------------- cross-validation


#: ``trainer(train_config, train_set, run_dir, resume, max_iters, device, progress) -> summary`` with
#: ``summary["finished"]`` and ``summary["weights"]``; the default is :func:`detector.train.train`.
Trainer = Callable[..., dict]


def _default_trainer(cfg, train_set, run_dir, resume, max_iters, device, progress) -> dict:
    from detector.train import train

    return train(cfg, train_set, run_dir, None, resume=resume, max_iters=max_iters, device=device, progress=progress)


def cv_table(per_fold: dict, keys: Sequence[str] = TABLE_KEYS) -> dict:
    """``{key: {"folds": {fold: value}, "avg": mean}}`` of the per-fold metric dicts (None where undefined)."""
    table = {}
    for key in keys:
        vals = {int(f): m.get(key) for f, m in sorted(per_fold.items())}
        defined = [v for v in vals.values() if v is not None]
        table[key] = {"folds": vals, "avg": float(np.mean(defined)) if defined and len(defined) == len(vals) else None}
    return table


def cv_table_markdown(table: dict, method: str) -> str:
    """The table in the paper's layout: one row per metric, columns F-1..F-10 and Avg."""
    folds = sorted({f for row in table.values() for f in row["folds"]})
    names = {"AP_theta_star": "AP<sup>Θ</sup><sub>★</sub>", "MR_theta_star": "MR<sup>Θ</sup><sub>★</sub>"}
    fmt = lambda v: "–" if v is None else f"{v:.1f}"  # noqa: E731
    lines = ["| Method | Metric | " + " | ".join(f"F-{f}" for f in folds) + " | Avg. |",
             "|---|---|" + "---|" * (len(folds) + 1)]
    for key, row in table.items():
        lines.append(f"| {method} | {names.get(key, key)} | " + " | ".join(fmt(row["folds"][f]) for f in folds)
                     + f" | {fmt(row['avg'])} |")
    return "\n".join(lines) + "\n\nIoU 0.75; ★: angle error 10° down to 2° in steps of 2° (Table FDDB).\n"


def _check_same_config(path: Path, config: dict) -> None:
    """Results in one output folder come from one training config: record it, refuse another."""
    if path.is_file():
        try:
            previous = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError, UnicodeDecodeError):
            previous = None
        if previous != json.loads(json.dumps(config)):
            raise InputError(str(path), None, "train_config",
                             "this output folder holds results of a different training config: use a new --out")
    else:
        atomic_write_json(path, config)


def cross_validate(fddb_root: str | Path, folds_dir: str | Path, out_dir: str | Path, train_config,
                   folds: Sequence[int] = tuple(range(1, N_FOLDS + 1)), device: str | None = None,
                   max_iters: int | None = None, progress: bool = True,
                   trainer: Trainer = _default_trainer, data_dir: str | Path | None = None,
                   results_dir: str | Path | None = None) -> dict:
    """Convert all ten folds, then for each fold in ``folds`` train on the other nine and evaluate on it.

    ``train_config``: a :class:`detector.config.TrainConfig` (its ``model.image_size`` sets the
    image size of the converted data; ``model.architecture`` picks Ellipse R-CNN or a baseline).
    Returns ``{"folds": {fold: metrics}, "table": cv_table(...)}`` and writes the outputs listed
    in the module docstring. ``data_dir``: where the converted folds go (default ``OUT/data``; several
    output folders, one per table row, can share one). ``results_dir``: where the record goes
    (``cv_config.json``, ``folds/fold-XX/metrics.json``, ``fddb_cv.json|md``; default ``OUT``): a
    results folder kept in the repository makes the finished folds survive a fresh machine, while
    the training runs, the converted data and the large ``predictions.json`` stay in ``OUT``.
    Raises RuntimeError when a training stops before its end
    (SIGINT / SIGTERM): rerun to resume.
    """
    out_dir = Path(out_dir)
    record = Path(results_dir) if results_dir is not None else out_dir
    folds = [int(f) for f in folds]
    bad = [f for f in folds if not 1 <= f <= N_FOLDS]
    if bad:
        raise InputError("command line", "--folds", None, f"folds are 1..{N_FOLDS}, got {bad}")
    _check_same_config(record / "cv_config.json", train_config.to_dict())
    sets = convert_folds(fddb_root, folds_dir, Path(data_dir) if data_dir is not None else out_dir / "data",
                         train_config.model.image_size, progress=progress)
    method = getattr(train_config.model, "architecture", "ellipse_rcnn")
    per_fold: dict[int, dict] = {}
    for f in range(1, N_FOLDS + 1):  # earlier finished folds count in the table too
        done = record / "folds" / f"fold-{f:02d}" / "metrics.json"
        if done.is_file():
            per_fold[f] = json.loads(done.read_text(encoding="utf-8"))
    for f in folds:
        if f in per_fold:
            continue
        run_dir = out_dir / "runs" / f"fold-{f:02d}"
        weights = run_dir / "model.safetensors"
        if not weights.is_file():
            summary = trainer(train_config, sets.train_sets[f], run_dir, (run_dir / "checkpoint.pt").is_file(),
                              max_iters, device, progress)
            if not summary.get("finished") or not weights.is_file():
                raise RuntimeError(f"training of fold {f} stopped at iteration {summary.get('iterations')}: "
                                   "rerun the same command to resume")
        detector = load_detector(weights, device)
        results, metrics = evaluate_fold(detector, sets.fold_sets[f])
        atomic_write_json(out_dir / "folds" / f"fold-{f:02d}" / "predictions.json", results, indent=None)
        atomic_write_json(record / "folds" / f"fold-{f:02d}" / "metrics.json", metrics)
        per_fold[f] = metrics
        if progress:
            print(f"fold {f}: " + ", ".join(f"{k} {metrics.get(k)}" for k in TABLE_KEYS), file=sys.stderr)
    table = cv_table(per_fold)
    summary = {"method": method, "folds": {str(f): m for f, m in sorted(per_fold.items())}, "table": table,
               "data": {"n_images": sets.n_images, "n_faces": sets.n_faces, "n_faces_dropped": sets.n_faces_dropped}}
    atomic_write_json(record / "fddb_cv.json", summary)
    atomic_write_text(record / "fddb_cv.md", cv_table_markdown(table, method))
    return summary


# ----------------------------------------------------------------------------- command line


def parse_folds(text: str | None) -> list[int]:
    """``"1-5"``, ``"1,3,7"`` or None (all ten) -> sorted fold numbers; InputError naming --folds."""
    if not text:
        return list(range(1, N_FOLDS + 1))
    folds: set[int] = set()
    try:
        for part in text.split(","):
            part = part.strip()
            if not part:
                continue
            lo, _, hi = part.partition("-")
            folds.update(range(int(lo), int(hi or lo) + 1))
    except ValueError:
        raise InputError("command line", "--folds", None, f"expected e.g. 1-5 or 1,3,7, got {text!r}") from None
    if not folds or min(folds) < 1 or max(folds) > N_FOLDS:
        raise InputError("command line", "--folds", None, f"folds are 1..{N_FOLDS}, got {text!r}")
    return sorted(folds)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m eval fddb-cv", description=__doc__.split("\n")[0])
    p.add_argument("--fddb-root", required=True,
                   help="folder of FDDB's original pictures (NAME.jpg or originalPics/NAME.jpg)")
    p.add_argument("--folds-dir", required=True,
                   help="FDDB-folds folder (FDDB-fold-XX.txt, FDDB-fold-XX-ellipseList.txt)")
    p.add_argument("--out", required=True, help="output folder (data, runs, per-fold results, fddb_cv.json/.md)")
    p.add_argument("--config", required=True,
                   help="training config JSON (TrainConfig fields; model.architecture picks the detector)")
    p.add_argument("--folds", help="evaluate only these folds, e.g. 1,2 or 1-5 (default: all ten)")
    p.add_argument("--max-iters", type=int, default=None, help="training iterations per fold (overrides the config)")
    p.add_argument("--device", default=None, help="cpu or cuda (default: cuda when available)")
    p.add_argument("--convert-only", action="store_true", help="only convert the folds into OUT/data")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def body() -> int:
        from detector.train import read_train_config

        cfg = read_train_config(args.config)
        folds = parse_folds(args.folds)
        if args.max_iters is not None and args.max_iters < 1:
            raise InputError("command line", "--max-iters", None, "must be >= 1")
        if args.convert_only:
            sets = convert_folds(args.fddb_root, args.folds_dir, Path(args.out) / "data", cfg.model.image_size,
                                 progress=not args.no_progress)
            print(json.dumps({"data_dir": str(sets.data_dir), "n_images": sets.n_images, "n_faces": sets.n_faces,
                              "n_faces_dropped": sets.n_faces_dropped}))
            return 0
        summary = cross_validate(args.fddb_root, args.folds_dir, args.out, cfg, folds, device=args.device,
                                 max_iters=args.max_iters, progress=not args.no_progress)
        print(json.dumps(summary["table"], indent=2))
        return 0

    return run_command("python -m eval fddb-cv", body, failures=(RuntimeError,))
