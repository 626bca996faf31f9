"""Scene files: ``poses.json`` (native or nerfstudio ``transforms.json``), ``detections.json``,
``gt.json`` / ``ellipsoids.json``, and atomic writers (DESIGN.md, "File formats").

Readers validate everything and raise :class:`InputError` naming the file, the
entry (``views[2]``, ``frames[0]``, ``ellipsoids[1]``) and the field
(``camera_to_world``, ``ellipse``...). Writers go through :func:`atomic_write_bytes`
(temporary file in the target's folder, fsync, ``os.replace``), so a reader never
sees a half-written file.

Image names
    Every view is keyed by its *image name*: a POSIX path relative to the views
    folder, normalised (``./a/b.png`` -> ``a/b.png``). Absolute paths and paths
    that leave the folder (``..``) are refused. The same normalisation is applied
    to ``detections.json`` so its names compare equal to the poses' names.

nerfstudio / instant-ngp ``transforms.json`` (recognised by a top-level ``frames``)
    * ``transform_matrix`` is camera-to-world in OpenGL axes (x right, y up,
      z back), 4x4 (or 3x4 without the last row); it is converted to OpenCV axes.
    * Intrinsics: ``fl_x``/``fl_y``/``cx``/``cy``/``w``/``h`` at the top level or per
      frame (a frame's own win). Instead of ``fl_x`` (``fl_y``) ``camera_angle_x``
      (``camera_angle_y``) may be given: ``fl = 0.5 w / tan(0.5 angle)``; a missing
      ``fl_y`` equals ``fl_x``; a missing ``cx``/``cy`` is ``w/2``/``h/2``.
    * Pixel convention: nerfstudio (like COLMAP and instant-ngp) puts pixel centres
      at ``i + 0.5``, our convention (OpenCV) at integers, so
      ``cx_ours = cx_nerfstudio - 0.5`` (same for ``cy``); the writer adds 0.5 back.
    * Lens distortion ``k1 k2 k3 p1 p2`` (nerfstudio's ``OPENCV`` model) is kept as OpenCV
      coefficients on the camera and the images are undistorted before detection
      (:func:`quadric_slam.camera.undistort_image`); ``k4`` (fisheye) or a non-pinhole
      ``camera_model`` is refused.
    * ``file_path`` is resolved against the views folder first, then against the
      folder of the transforms file (nerfstudio's own rule), and the image name is
      the found file's path relative to the views folder (e.g. ``images/f_001.png``
      with ``--views scene/images`` gives ``f_001.png``). A ``file_path`` without an
      extension is matched to an existing file with one of ``IMAGE_EXTENSIONS``.
      Without a views folder the name is the normalised ``file_path`` as written.
"""
from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from .camera import OPENGL_TO_OPENCV, Camera, is_rotation
from .ellipse import normalize_ellipses
from .ellipsoid import Ellipsoid
from .errors import InputError
from .json_fields import MAX_ABS_NUMBER, MAX_ID  # noqa: F401  (re-exported: the limits of every reader)
from .json_fields import integer as _integer
from .json_fields import is_number as _is_number
from .json_fields import number as _number
from .json_fields import short_repr as _short

ROTATION_TOLERANCE = 1e-4  # max |R^T R - I| accepted in files; re-orthonormalised on read
LAST_ROW_TOLERANCE = 1e-9
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".exr", ".webp")
NERFSTUDIO_PIXEL_OFFSET = 0.5  # nerfstudio pixel centres sit at i + 0.5, ours at i
_DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")
_PINHOLE_MODELS = ("PINHOLE", "OPENCV", "SIMPLE_PINHOLE", "PERSPECTIVE")
_INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "camera_angle_x", "camera_angle_y") + _DISTORTION_KEYS


# ----------------------------------------------------------------------------- records


@dataclass
class Detection:
    """One detection of one image (pixels, radians; see DESIGN.md detections.json).

    ``ellipse`` (5,) is normalised (``a >= b``, theta in (-pi/2, pi/2]); ``sigma`` (5,)
    holds the 1-sigma uncertainties of ``(cx, cy, a, b, theta)`` (swapped with a and b
    when normalising swaps them); ``visible_box`` is ``[x0, y0, x1, y1]``.
    """

    ellipse: np.ndarray
    score: float | None = None
    visible_box: np.ndarray | None = None
    sigma: np.ndarray | None = None
    object_id: int | None = None


@dataclass
class EllipsoidRecord:
    """One object of ``gt.json`` / ``ellipsoids.json``; the optional extras belong to ``ellipsoids.json``.

    ``detections`` are ``(image, index)`` pairs into the detections.json that was used;
    ``covariance`` is 9x9 over (position, rotation, log-radii).
    """

    id: int
    ellipsoid: Ellipsoid
    views: list[str] | None = None
    detections: list[tuple[str, int]] | None = None
    reprojection_rms_px: float | None = None
    covariance: np.ndarray | None = None
    kind: str | None = None  # gt.json: what the object is (e.g. "apple", "pear"), for the report


# ----------------------------------------------------------------------------- atomic writes


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically: a temporary file in the same folder, fsync, ``os.replace``.

    The parent folder is created if needed. On any failure the temporary file is removed
    and ``path`` is left as it was. The new file gets the usual ``0666 & ~umask`` mode.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def atomic_write_text(path: str | os.PathLike, text: str, encoding: str = "utf-8") -> None:
    """Write ``text`` atomically (see :func:`atomic_write_bytes`)."""
    atomic_write_bytes(path, text.encode(encoding))


def _jsonable(obj: Any) -> Any:
    """``obj`` as plain JSON types (numpy arrays and scalars, tuples, paths, mapping keys as strings)."""
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.ndarray, np.generic, Path)):
        return _json_default(obj)
    return obj


def _json_default(obj: Any) -> Any:
    """The encoder's hook for what JSON has no type for: numpy arrays and scalars, paths, other mappings."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, Mapping):
        return dict(obj)
    raise TypeError(f"Object of type {type(obj).__name__} is not JSON serializable")


# one-line values: the C encoder (json uses it only without ``indent``), numpy converted as it goes
_ONE_LINE = json.JSONEncoder(allow_nan=False, default=_json_default)


def _dumps_layered(obj: Any, indent: int, levels: int, depth: int = 0) -> str:
    """JSON text with the outer ``levels`` of objects and arrays indented, one line for each value below.

    The one-line values go through the C encoder (``json.dumps`` without ``indent`` is pure Python only
    with it), so large files of records (detections, ellipsoids) are written several times faster.
    """
    if isinstance(obj, np.ndarray) and depth < levels:
        obj = obj.tolist()
    if depth >= levels or not isinstance(obj, (Mapping, list, tuple)) or not obj:
        return _ONE_LINE.encode(obj)
    pad, inner = " " * (indent * depth), " " * (indent * (depth + 1))
    if isinstance(obj, Mapping):
        items = [f"{inner}{json.dumps(str(k))}: {_dumps_layered(v, indent, levels, depth + 1)}" for k, v in obj.items()]
        return "{\n" + ",\n".join(items) + "\n" + pad + "}"
    return "[\n" + ",\n".join(inner + _dumps_layered(v, indent, levels, depth + 1) for v in obj) + "\n" + pad + "]"


def _dumps(obj: Any, indent: int | None, one_line_below: int | None) -> str:
    if indent is not None and one_line_below is not None:
        return _dumps_layered(obj, indent, one_line_below)
    return json.dumps(obj, indent=indent, allow_nan=False, default=_json_default)


def atomic_write_json(path: str | os.PathLike, obj: Any, indent: int | None = 2,
                      one_line_below: int | None = None) -> None:
    """Write ``obj`` as JSON atomically; numpy arrays/scalars become lists/numbers.

    ``one_line_below``: objects and arrays nested deeper than this many levels are written on one line each
    (for large files of records; None: every level indented). Raises ``ValueError`` (before touching ``path``)
    for NaN or infinite numbers, which JSON cannot represent.
    """
    try:  # numpy converted by the encoder as it goes (no copy of the whole document first) ...
        text = _dumps(obj, indent, one_line_below)
    except TypeError:  # ... unless a mapping has keys JSON cannot take (numpy integers): convert first
        text = _dumps(_jsonable(obj), indent, one_line_below)
    atomic_write_text(path, text + "\n")


# ----------------------------------------------------------------------------- validation helpers


def _read_json_object(path: str | os.PathLike) -> dict:
    file = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(file, None, None, "no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(file, None, None, f"cannot be read ({exc})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(file, None, None, f"invalid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}") from None
    except (ValueError, RecursionError) as exc:  # e.g. an integer past Python's 4300-digit limit, or nesting too deep
        raise InputError(file, None, None, f"invalid JSON: {str(exc).splitlines()[0][:120]}") from None
    if not isinstance(data, dict):
        raise InputError(file, None, None, f"the top level must be a JSON object, got {type(data).__name__}")
    return data


def _require(obj: dict, key: str, file: str, entry: str | None) -> Any:
    if key not in obj:
        raise InputError(file, entry, key, "missing")
    return obj[key]


def _positive(value: Any, file: str, entry: str | None, field: str) -> float:
    x = _number(value, file, entry, field)
    if x <= 0:
        raise InputError(file, entry, field, f"must be positive, got {x:g}")
    return x


def _positive_int(value: Any, file: str, entry: str | None, field: str) -> int:
    x = _positive(value, file, entry, field)
    if x != int(x):
        raise InputError(file, entry, field, f"must be a whole number of pixels, got {x:g}")
    return int(x)


def _array(value: Any, shape: tuple[int, ...], file: str, entry: str | None, field: str) -> np.ndarray:
    """A finite float array of exactly ``shape`` from nested JSON lists (bools and strings refused)."""

    def check(v: Any, dims: tuple[int, ...]) -> None:
        if not dims:
            if not _is_number(v):
                raise InputError(file, entry, field, f"must hold numbers, found {_short(v)}")
            if isinstance(v, int) or math.isfinite(v):  # NaN / inf get "must hold finite numbers" below
                _number(v, file, entry, field)  # the range check
            return
        if not isinstance(v, list) or len(v) != dims[0]:
            raise InputError(file, entry, field, f"must be an array of shape {list(shape)}")
        for item in v:
            check(item, dims[1:])

    if (len(shape) == 1 and type(value) is list and len(value) == shape[0]
            and all(type(v) is float and math.isfinite(v) and abs(v) <= MAX_ABS_NUMBER for v in value)):
        return np.array(value)  # the common case, a flat list of finite floats in range
    check(value, shape)  # names the first entry that is not a finite number in range
    arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise InputError(file, entry, field, "must hold finite numbers")
    return arr


def _rotation(r: np.ndarray, file: str, entry: str | None, field: str) -> np.ndarray:
    """Validate a 3x3 rotation to ``ROTATION_TOLERANCE`` and return its nearest proper rotation (SVD)."""
    if not is_rotation(r, tol=ROTATION_TOLERANCE):
        if np.linalg.det(r) < 0 and is_rotation(-r, tol=ROTATION_TOLERANCE):
            raise InputError(file, entry, field, "is a reflection (determinant -1), not a rotation")
        dev = float(np.abs(r.T @ r - np.eye(3)).max())
        raise InputError(file, entry, field,
                         f"is not a rotation (max |R^T R - I| = {dev:.2e}, det = {np.linalg.det(r):.6f})")
    u, _, vt = np.linalg.svd(r)
    return u @ vt


def _rigid(value: Any, file: str, entry: str | None, field: str) -> np.ndarray:
    m = _array(value, (4, 4), file, entry, field)
    if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0], atol=LAST_ROW_TOLERANCE, rtol=0):
        raise InputError(file, entry, field, f"last row must be [0, 0, 0, 1], got {m[3].tolist()}")
    out = np.eye(4)
    out[:3, :3] = _rotation(m[:3, :3], file, entry, field)
    out[:3, 3] = m[:3, 3]
    return out


def _intrinsic_matrix(value: Any, file: str, entry: str | None, field: str = "K") -> np.ndarray:
    k = _array(value, (3, 3), file, entry, field)
    if not np.allclose(k[2], [0.0, 0.0, 1.0], atol=1e-12) or abs(k[1, 0]) > 1e-12:
        raise InputError(file, entry, field, "must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
    if k[0, 0] <= 0 or k[1, 1] <= 0:
        raise InputError(file, entry, field, f"focal lengths must be positive, got fx={k[0, 0]:g}, fy={k[1, 1]:g}")
    return k


def normalize_image_name(name: Any, file: str, entry: str | None, field: str = "image") -> str:
    """The image name as a normalised POSIX path relative to the views folder.

    Raises :class:`InputError` for a non-string, an empty name, an absolute path or
    one that leaves the folder through ``..``.
    """
    if not isinstance(name, str) or not name.strip():
        raise InputError(file, entry, field, "must be a non-empty file name")
    posix = name.replace("\\", "/")
    if posix.startswith("/") or PurePosixPath(posix).is_absolute() or (len(posix) > 1 and posix[1] == ":"):
        raise InputError(file, entry, field, f"{name!r} is absolute; it must be relative to the views folder")
    parts: list[str] = []
    for part in PurePosixPath(posix).parts:
        if part in ("", "."):
            continue
        if part == "..":
            if not parts:
                raise InputError(file, entry, field, f"{name!r} leaves the views folder")
            parts.pop()
        else:
            parts.append(part)
    if not parts:
        raise InputError(file, entry, field, f"{name!r} names no file")
    return "/".join(parts)


def image_path(views_dir: str | os.PathLike, name: str) -> Path:
    """The file of image ``name`` (as keyed by :func:`load_poses`) inside ``views_dir``."""
    return Path(views_dir) / PurePosixPath(name)


def _check_views_dir(views_dir: str | os.PathLike | None) -> Path | None:
    if views_dir is None:
        return None
    d = Path(views_dir)
    if not d.is_dir():
        raise InputError(str(d), None, None, "the views folder does not exist")
    return d


def _check_unique(name: str, seen: dict[str, int], file: str, entry: str, field: str, collection: str) -> None:
    if name in seen:
        raise InputError(file, entry, field, f"{name!r} is listed twice (also {collection}[{seen[name]}])")


# ----------------------------------------------------------------------------- poses.json


def load_poses(path: str | os.PathLike, views_dir: str | os.PathLike | None = None) -> dict[str, Camera]:
    """Read ``poses.json`` (native or nerfstudio form) into ``{image name: Camera}`` in file order, or a
    COLMAP sparse model folder (text or binary; :mod:`quadric_slam.colmap_io`, views sorted by name).

    ``views_dir`` is the folder holding the images; when given, every image must exist
    there (and nerfstudio ``file_path`` values are resolved against it, see the module
    docstring). Rotations within ``ROTATION_TOLERANCE`` of orthonormal are accepted and
    re-orthonormalised. Raises :class:`InputError` for any problem.
    """
    file = str(path)
    vdir = _check_views_dir(views_dir)
    colmap_dir = _colmap_model_path(Path(path))
    if colmap_dir is not None:
        from .colmap_io import load_colmap_poses

        return load_colmap_poses(colmap_dir, vdir).cameras
    data = _read_json_object(path)
    if "frames" in data:
        return _load_nerfstudio(data, file, Path(path).parent, vdir)
    return _load_native(data, file, vdir)


def poses_are_scale_free(path: str | os.PathLike) -> bool:
    """True when ``path`` is a COLMAP model (structure from motion: units unknown); poses.json and
    transforms.json are in metres (DESIGN.md)."""
    return _colmap_model_path(Path(path)) is not None


def _colmap_model_path(path: Path) -> Path | None:
    """The folder to read as a COLMAP model when ``path`` is one (a folder, or one of its
    ``cameras``/``images``/``points3D`` ``.txt``/``.bin`` files); None for a JSON poses file."""
    if path.is_dir():
        return path
    if (path.is_file() and path.stem in ("cameras", "images", "points3D", "rigs", "frames")
            and path.suffix in (".txt", ".bin")):
        return path.parent
    return None


def _named_views(views: list, file: str):
    """``(entry, view, image name)`` for each ``views[i]``: a JSON object with an ``image`` name
    that no earlier view has (InputError naming ``file`` and the entry otherwise)."""
    seen: dict[str, int] = {}
    for i, view in enumerate(views):
        entry = f"views[{i}]"
        if not isinstance(view, dict):
            raise InputError(file, entry, None, "must be a JSON object")
        name = normalize_image_name(_require(view, "image", file, entry), file, entry)
        _check_unique(name, seen, file, entry, "image", "views")
        seen[name] = i
        yield entry, view, name


def _load_native(data: dict, file: str, vdir: Path | None) -> dict[str, Camera]:
    views = _require(data, "views", file, None)
    if not isinstance(views, list) or not views:
        raise InputError(file, None, "views", "must be a non-empty array of views")
    top_k = _intrinsic_matrix(data["K"], file, None) if "K" in data else None
    top_w = _positive_int(data["width"], file, None, "width") if "width" in data else None
    top_h = _positive_int(data["height"], file, None, "height") if "height" in data else None
    cameras: dict[str, Camera] = {}
    for entry, view, name in _named_views(views, file):
        if vdir is not None and not image_path(vdir, name).is_file():
            raise InputError(file, entry, "image", f"no file {name!r} in the views folder {str(vdir)!r}")
        k = _intrinsic_matrix(view["K"], file, entry) if "K" in view else top_k
        w = _positive_int(view["width"], file, entry, "width") if "width" in view else top_w
        h = _positive_int(view["height"], file, entry, "height") if "height" in view else top_h
        for field, value in (("K", k), ("width", w), ("height", h)):
            if value is None:
                raise InputError(file, entry, field, "missing (give it at the top level or in the view)")
        c2w = _rigid(_require(view, "camera_to_world", file, entry), file, entry, "camera_to_world")
        cameras[name] = Camera(k, w, h, c2w)
    return cameras


def _nerfstudio_intrinsics(frame: dict, top: dict, file: str,
                           entry: str) -> tuple[np.ndarray, int, int, np.ndarray | None]:
    def get(key: str) -> tuple[Any, str | None]:
        if key in frame:
            return frame[key], entry
        if key in top:
            return top[key], None
        return None, None

    model, model_entry = get("camera_model")
    if model is not None and (not isinstance(model, str) or model.upper() not in _PINHOLE_MODELS):
        raise InputError(file, model_entry, "camera_model",
                         f"{model!r} is not a pinhole model (supported: {', '.join(_PINHOLE_MODELS)})")
    coeffs = {}
    for key in _DISTORTION_KEYS:
        value, where = get(key)
        coeffs[key] = 0.0 if value is None else _number(value, file, where, key)
        if key == "k4" and coeffs[key] != 0.0:
            raise InputError(file, where, key,
                             "k4 (a fisheye or rational lens) is not supported; undistort the images and set it to 0")
    # OpenCV order (k1, k2, p1, p2, k3); localize undistorts the images with it before detection
    dist = np.array([coeffs["k1"], coeffs["k2"], coeffs["p1"], coeffs["p2"], coeffs["k3"]])
    sizes = []
    for key in ("w", "h"):
        value, where = get(key)
        if value is None:
            raise InputError(file, entry, key, "missing (give it at the top level or in the frame)")
        sizes.append(_positive_int(value, file, where, key))
    w, h = sizes
    focals = []
    for fl_key, angle_key, size in (("fl_x", "camera_angle_x", w), ("fl_y", "camera_angle_y", h)):
        fl, where = get(fl_key)
        if fl is not None:
            focals.append(_positive(fl, file, where, fl_key))
            continue
        angle, where = get(angle_key)
        if angle is not None:
            a = _number(angle, file, where, angle_key)
            if not 0.0 < a < math.pi:
                raise InputError(file, where, angle_key, f"must be in (0, pi) radians, got {a:g}")
            focals.append(0.5 * size / math.tan(0.5 * a))
        elif fl_key == "fl_y":
            focals.append(focals[0])
        else:
            raise InputError(file, entry, "fl_x", "missing (give fl_x or camera_angle_x)")
    center = []
    for key, size in (("cx", w), ("cy", h)):
        value, where = get(key)
        c = 0.5 * size if value is None else _number(value, file, where, key)
        center.append(c - NERFSTUDIO_PIXEL_OFFSET)
    k = np.array([[focals[0], 0.0, center[0]], [0.0, focals[1], center[1]], [0.0, 0.0, 1.0]])
    return k, w, h, (dist if np.any(dist) else None)


def _resolve_nerfstudio_path(value: Any, file: str, entry: str, poses_dir: Path, vdir: Path | None) -> str:
    if vdir is None:
        return normalize_image_name(value, file, entry, "file_path")
    if not isinstance(value, str) or not value.strip():
        raise InputError(file, entry, "file_path", "must be a non-empty file name")
    vroot = Path(os.path.abspath(vdir))
    candidates = []
    posix = value.replace("\\", "/")
    for base in (vroot, Path(os.path.abspath(poses_dir))):
        p = Path(os.path.normpath(base / posix))
        try:
            rel = p.relative_to(vroot)
        except ValueError:
            continue  # outside the views folder
        if rel.parts:
            candidates.append(p)
    for p in candidates:
        found = p if p.is_file() else None
        if found is None and not p.suffix:
            found = next((p.with_name(p.name + ext)
                          for ext in IMAGE_EXTENSIONS + tuple(e.upper() for e in IMAGE_EXTENSIONS)
                          if p.with_name(p.name + ext).is_file()), None)
        if found is not None:
            return found.relative_to(vroot).as_posix()
    if not candidates:
        raise InputError(file, entry, "file_path", f"{value!r} leaves the views folder {str(vdir)!r}")
    raise InputError(file, entry, "file_path", f"no image {value!r} in the views folder {str(vdir)!r}")


def _load_nerfstudio(data: dict, file: str, poses_dir: Path, vdir: Path | None) -> dict[str, Camera]:
    frames = data["frames"]
    if not isinstance(frames, list) or not frames:
        raise InputError(file, None, "frames", "must be a non-empty array of frames")
    cameras: dict[str, Camera] = {}
    seen: dict[str, int] = {}
    for i, frame in enumerate(frames):
        entry = f"frames[{i}]"
        if not isinstance(frame, dict):
            raise InputError(file, entry, None, "must be a JSON object")
        name = _resolve_nerfstudio_path(_require(frame, "file_path", file, entry), file, entry, poses_dir, vdir)
        _check_unique(name, seen, file, entry, "file_path", "frames")
        seen[name] = i
        k, w, h, dist = _nerfstudio_intrinsics(frame, data, file, entry)
        matrix = _require(frame, "transform_matrix", file, entry)
        if isinstance(matrix, list) and len(matrix) == 3:  # a 3x4 [R | t] (some instant-ngp exports)
            matrix = matrix + [[0.0, 0.0, 0.0, 1.0]]
        c2w_gl = _rigid(matrix, file, entry, "transform_matrix")
        cameras[name] = Camera.from_opengl(k, w, h, c2w_gl, distortion=dist)
    return cameras


def save_poses(path: str | os.PathLike, cameras: Mapping[str, Camera]) -> None:
    """Write native ``poses.json``; K/width/height go to the top level when all views share them."""
    cams = list(cameras.items())
    if not cams:
        raise ValueError("no cameras to write")
    first = cams[0][1]
    shared = all(np.array_equal(c.K, first.K) and c.width == first.width and c.height == first.height for _, c in cams)
    out: dict[str, Any] = {}
    if shared:
        out.update(K=first.K, width=first.width, height=first.height)
    views = []
    for name, cam in cams:
        view: dict[str, Any] = {"image": name}
        if not shared:
            view.update(K=cam.K, width=cam.width, height=cam.height)
        view["camera_to_world"] = cam.camera_to_world
        views.append(view)
    out["views"] = views
    atomic_write_json(path, out)


def save_nerfstudio_transforms(path: str | os.PathLike, cameras: Mapping[str, Camera]) -> None:
    """Write the nerfstudio ``transforms.json`` form (OpenGL axes, pixel centres at ``i + 0.5``).

    ``file_path`` is the image name, so read it back with the same views folder (or with
    the views folder being the folder of ``path``). Raises ``ValueError`` for a K with skew.
    """
    cams = list(cameras.items())
    if not cams:
        raise ValueError("no cameras to write")

    def intrinsics(cam: Camera) -> dict[str, Any]:
        if cam.K[0, 1] != 0.0:
            raise ValueError("nerfstudio transforms cannot hold a skewed K (K[0, 1] != 0)")
        return {
            "fl_x": float(cam.K[0, 0]), "fl_y": float(cam.K[1, 1]),
            "cx": float(cam.K[0, 2]) + NERFSTUDIO_PIXEL_OFFSET, "cy": float(cam.K[1, 2]) + NERFSTUDIO_PIXEL_OFFSET,
            "w": cam.width, "h": cam.height,
        }

    per_cam = [intrinsics(c) for _, c in cams]
    shared = all(p == per_cam[0] for p in per_cam)
    out: dict[str, Any] = {"camera_model": "OPENCV"}
    if shared:
        out.update(per_cam[0])
    frames = []
    for (name, cam), intr in zip(cams, per_cam):
        frame: dict[str, Any] = {"file_path": name, "transform_matrix": cam.camera_to_world @ OPENGL_TO_OPENCV}
        if not shared:
            frame.update(intr)
        frames.append(frame)
    out["frames"] = frames
    atomic_write_json(path, out)


# ----------------------------------------------------------------------------- detections.json


def load_detections(path: str | os.PathLike) -> dict[str, list[Detection]]:
    """Read ``detections.json`` into ``{image name: [Detection, ...]}`` in file order.

    Validates shapes and values (finite numbers, axes > 0, score in [0, 1], sigma > 0,
    visible_box with x0 <= x1 and y0 <= y1, integer object_id, no image listed twice).
    Cross-check the names against the poses with :func:`check_detections_match_poses`.
    """
    return parse_detections(_read_json_object(path), str(path))


def parse_detections(data: Any, file: str = "detections.json") -> dict[str, list[Detection]]:
    """Validate a parsed ``detections.json`` (the one validator of the format, also used by the
    metrics) into ``{image name: [Detection, ...]}`` in file order; errors name ``file``."""
    if not isinstance(data, dict):
        raise InputError(file, None, None, "must be a JSON object")
    views = _require(data, "views", file, None)
    if not isinstance(views, list):
        raise InputError(file, None, "views", "must be an array of views")
    out: dict[str, list[Detection]] = {}
    for entry, view, name in _named_views(views, file):
        dets = _require(view, "detections", file, entry)
        if not isinstance(dets, list):
            raise InputError(file, entry, "detections", "must be an array")
        parsed = [_parse_detection(d, file, f"{entry}.detections[{j}]") for j, d in enumerate(dets)]
        if parsed:  # normalise the view's ellipses at once (validated: finite, positive axes)
            for d, e in zip(parsed, normalize_ellipses(np.stack([d.ellipse for d in parsed]))):
                d.ellipse = e
        out[name] = parsed
    return out


def _parse_detection(d: Any, file: str, entry: str) -> Detection:
    if not isinstance(d, dict):
        raise InputError(file, entry, None, "must be a JSON object")
    e = _array(_require(d, "ellipse", file, entry), (5,), file, entry, "ellipse")
    if e[2] <= 0 or e[3] <= 0:
        raise InputError(file, entry, "ellipse", f"axes a and b must be positive, got a={e[2]:g}, b={e[3]:g}")
    score = None
    if d.get("score") is not None:
        score = _number(d["score"], file, entry, "score")
        if not 0.0 <= score <= 1.0:
            raise InputError(file, entry, "score", f"must be in [0, 1], got {score:g}")
    box = None
    if d.get("visible_box") is not None:
        box = _array(d["visible_box"], (4,), file, entry, "visible_box")
        if box[2] < box[0] or box[3] < box[1]:
            raise InputError(file, entry, "visible_box",
                             f"must be [x0, y0, x1, y1] with x0 <= x1 and y0 <= y1, got {box.tolist()}")
    sigma = None
    if d.get("sigma") is not None:
        sigma = _array(d["sigma"], (5,), file, entry, "sigma")
        if np.any(sigma <= 0):
            raise InputError(file, entry, "sigma", f"must be positive, got {sigma.tolist()}")
        if e[2] < e[3]:  # normalising swapped a and b: their sigmas follow
            sigma = sigma[[0, 1, 3, 2, 4]]
    object_id = None
    if d.get("object_id") is not None:
        object_id = _integer(d["object_id"], file, entry, "object_id")
    return Detection(ellipse=e, score=score, visible_box=box, sigma=sigma, object_id=object_id)  # not yet normalised


def check_detections_match_poses(
    detections: Mapping[str, Sequence[Detection]],
    cameras: Mapping[str, Camera],
    detections_file: str = "detections.json",
) -> None:
    """Raise :class:`InputError` (``views[i].image``) for a detection view whose image is not in the poses."""
    for i, name in enumerate(detections):
        if name not in cameras:
            raise InputError(detections_file, f"views[{i}]", "image", f"{name!r} is not a view of poses.json")


def save_detections(path: str | os.PathLike, detections: Mapping[str, Sequence[Detection]]) -> None:
    """Write ``detections.json`` (optional fields only where set), views in mapping order."""
    views = []
    for name, dets in detections.items():
        items = []
        for d in dets:
            item: dict[str, Any] = {"ellipse": np.asarray(d.ellipse, float).reshape(5)}
            if d.score is not None:
                item["score"] = float(d.score)
            if d.visible_box is not None:
                item["visible_box"] = np.asarray(d.visible_box, float).reshape(4)
            if d.sigma is not None:
                item["sigma"] = np.asarray(d.sigma, float).reshape(5)
            if d.object_id is not None:
                item["object_id"] = int(d.object_id)
            items.append(item)
        views.append({"image": name, "detections": items})
    atomic_write_json(path, {"views": views}, one_line_below=4)  # one line per detection


# ----------------------------------------------------------------------------- gt.json / ellipsoids.json


def load_ellipsoids(path: str | os.PathLike) -> list[EllipsoidRecord]:
    """Read ``gt.json`` or ``ellipsoids.json`` into records in file order.

    ``units`` must be ``"m"`` when present (absent means metres). Ids must be unique
    integers; radii positive; rotations proper (re-orthonormalised). The extras
    (``views``, ``detections``, ``reprojection_rms_px``, ``covariance``, gt.json's ``kind``) are
    validated when present: covariance 9x9, finite, symmetric and positive semi-definite.
    """
    file = str(path)
    data = _read_json_object(path)
    if "units" in data and data["units"] != "m":
        raise InputError(file, None, "units", f"must be \"m\" (metres), got {json.dumps(data['units'])[:40]}")
    items = _require(data, "ellipsoids", file, None)
    if not isinstance(items, list):
        raise InputError(file, None, "ellipsoids", "must be an array")
    records: list[EllipsoidRecord] = []
    seen: dict[int, int] = {}
    for i, item in enumerate(items):
        entry = f"ellipsoids[{i}]"
        if not isinstance(item, dict):
            raise InputError(file, entry, None, "must be a JSON object")
        oid = _integer(_require(item, "id", file, entry), file, entry, "id")
        if oid in seen:
            raise InputError(file, entry, "id", f"{oid} is used twice (also ellipsoids[{seen[oid]}])")
        seen[oid] = i
        center = _array(_require(item, "center", file, entry), (3,), file, entry, "center")
        radii = _array(_require(item, "radii", file, entry), (3,), file, entry, "radii")
        if np.any(radii <= 0):
            raise InputError(file, entry, "radii", f"must be positive, got {radii.tolist()}")
        rot = _rotation(_array(_require(item, "rotation", file, entry), (3, 3), file, entry, "rotation"),
                        file, entry, "rotation")
        rec = EllipsoidRecord(id=oid, ellipsoid=Ellipsoid(center, radii, rot))
        if item.get("views") is not None:
            v = item["views"]
            if not isinstance(v, list):
                raise InputError(file, entry, "views", "must be an array of image names")
            rec.views = [normalize_image_name(n, file, entry, f"views[{j}]") for j, n in enumerate(v)]
        if item.get("detections") is not None:
            rec.detections = _parse_detection_refs(item["detections"], file, entry)
        if item.get("reprojection_rms_px") is not None:
            rms = _number(item["reprojection_rms_px"], file, entry, "reprojection_rms_px")
            if rms < 0:
                raise InputError(file, entry, "reprojection_rms_px", f"must be >= 0, got {rms:g}")
            rec.reprojection_rms_px = rms
        if item.get("covariance") is not None:
            rec.covariance = _covariance(item["covariance"], file, entry)
        if item.get("kind") is not None:
            if not isinstance(item["kind"], str):
                raise InputError(file, entry, "kind", f"must be a string, got {json.dumps(item['kind'])[:40]}")
            rec.kind = item["kind"]
        records.append(rec)
    return records


def _parse_detection_refs(value: Any, file: str, entry: str) -> list[tuple[str, int]]:
    if not isinstance(value, list):
        raise InputError(file, entry, "detections", "must be an array of [image, index] pairs")
    refs = []
    for j, pair in enumerate(value):
        field = f"detections[{j}]"
        if not isinstance(pair, list) or len(pair) != 2:
            raise InputError(file, entry, field, "must be an [image, index] pair")
        name = normalize_image_name(pair[0], file, entry, field)
        idx = _integer(pair[1], file, entry, field)
        if idx < 0:
            raise InputError(file, entry, field, f"index must be non-negative, got {idx}")
        refs.append((name, idx))
    return refs


def _covariance(value: Any, file: str, entry: str) -> np.ndarray:
    cov = _array(value, (9, 9), file, entry, "covariance")
    scale = max(float(np.abs(cov).max()), 1e-300)
    if not np.allclose(cov, cov.T, atol=1e-9 * scale, rtol=0):
        raise InputError(file, entry, "covariance", "must be symmetric")
    cov = 0.5 * (cov + cov.T)
    if np.linalg.eigvalsh(cov).min() < -1e-9 * scale:
        raise InputError(file, entry, "covariance", "must be positive semi-definite")
    return cov


def check_ellipsoid_references(
    records: Iterable[EllipsoidRecord],
    detections: Mapping[str, Sequence[Detection]],
    ellipsoids_file: str = "ellipsoids.json",
) -> None:
    """Raise :class:`InputError` when a record's ``detections`` pair names a missing image or index."""
    for i, rec in enumerate(records):
        for j, (name, idx) in enumerate(rec.detections or ()):
            if name not in detections or idx >= len(detections[name]):
                raise InputError(ellipsoids_file, f"ellipsoids[{i}]", f"detections[{j}]",
                                 f"[{name!r}, {idx}] is not a detection of the detections file")


def file_sha256(path: str | os.PathLike) -> str:
    """The SHA-256 of a file's bytes, as hex (``ellipsoids.json``'s ``detections_sha256``)."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def check_detections_hash(ellipsoids_path: str | os.PathLike, detections_path: str | os.PathLike) -> None:
    """InputError unless ``detections_path`` is the detections.json that ``ellipsoids_path`` was built from:
    its ``detections_sha256`` must match the file's SHA-256 (a file without the field is not checked:
    ellipsoids written by hand, or before the field existed)."""
    file = str(ellipsoids_path)
    data = _read_json_object(ellipsoids_path)
    want = data.get("detections_sha256")
    if want is None:
        return
    if not isinstance(want, str) or len(want) != 64:
        raise InputError(file, None, "detections_sha256", "must be a SHA-256 hex digest (64 characters)")
    try:
        have = file_sha256(detections_path)
    except OSError as exc:
        raise InputError(str(detections_path), None, None, f"cannot be read ({exc.strerror or exc})") from None
    if have != want:
        raise InputError(file, None, "detections_sha256",
                         f"{str(detections_path)!r} is not the detections file these ellipsoids were built from "
                         "(its SHA-256 differs): its [image, index] references would be wrong")


def save_ellipsoids(path: str | os.PathLike, records: Iterable[EllipsoidRecord]) -> None:
    """Write ``gt.json`` / ``ellipsoids.json`` (``units: "m"``); extras only where set."""
    items = []
    for rec in records:
        e = rec.ellipsoid
        item: dict[str, Any] = {"id": int(rec.id), "center": e.center, "radii": e.radii, "rotation": e.rotation}
        if rec.views is not None:
            item["views"] = list(rec.views)
        if rec.detections is not None:
            item["detections"] = [[str(n), int(k)] for n, k in rec.detections]
        if rec.reprojection_rms_px is not None:
            item["reprojection_rms_px"] = float(rec.reprojection_rms_px)
        if rec.covariance is not None:
            cov = np.asarray(rec.covariance, float)
            if cov.shape != (9, 9):
                raise ValueError(f"covariance must be 9x9, got {cov.shape}")
            item["covariance"] = cov
        items.append(item)
    atomic_write_json(path, {"units": "m", "ellipsoids": items})


load_gt = load_ellipsoids
