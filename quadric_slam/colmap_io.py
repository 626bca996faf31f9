"""COLMAP sparse models as poses (DESIGN.md, "File formats": poses.json alternatives).

A COLMAP sparse model is a folder with ``cameras``, ``images`` and ``points3D``
files, either all ``.txt`` or all ``.bin`` (COLMAP 4 adds ``rigs`` and
``frames``). It is read with ``pycolmap`` (the maintained COLMAP bindings), so
both forms and every COLMAP version that pycolmap reads are accepted. A folder
that holds a single model in a subfolder (``sparse/`` with ``sparse/0/``) is
accepted too.

Conventions
    * ``cam_from_world`` is world-to-camera in OpenCV axes (x right, y down,
      z forward), the same axes as ours; ``camera_to_world`` is its inverse.
    * COLMAP puts pixel centres at ``i + 0.5``, we put them at ``i`` (DESIGN.md,
      "Pixels"), so ``cx_ours = cx_colmap - 0.5`` (and ``cy``).
    * Camera models: ``SIMPLE_PINHOLE`` and ``PINHOLE`` are used as they are.
      ``SIMPLE_RADIAL``, ``RADIAL``, ``OPENCV`` and ``FULL_OPENCV`` carry lens
      distortion; it is kept as OpenCV coefficients ``(k1, k2, p1, p2[, k3, k4,
      k5, k6])`` on the :class:`~quadric_slam.camera.Camera`, and ``localize``
      undistorts each image with OpenCV before detection, keeping ``K`` (see
      :func:`quadric_slam.camera.undistort_image`). Every other model (fisheye,
      thin-prism...) is refused with a clear error.
    * Image names are COLMAP's ``NAME`` (relative to the image folder COLMAP
      ran on), which must name a file in the views folder. Images without a
      registered pose are skipped (``unposed`` lists them).
    * Units: structure from motion has no metric scale; the model's units are
      whatever the reconstruction chose (``localize`` warns unless a scale is
      given, e.g. ``--known-distance`` or ``--fruit-diameter``).
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .camera import Camera, invert_rigid
from .errors import InputError

COLMAP_PIXEL_OFFSET = 0.5  # COLMAP pixel centres sit at i + 0.5, ours at i
MODEL_FILES = ("cameras", "images", "points3D")
PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")
DISTORTED_MODELS = ("SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")


@dataclass
class ColmapPoses:
    """The posed views of a COLMAP model: ``cameras`` keyed by image name (sorted by name), the
    names of the model's images that have no pose, and the model folder actually read."""

    cameras: dict[str, Camera]
    unposed: list[str] = field(default_factory=list)
    model_dir: Path | None = None


def _has_model(folder: Path) -> bool:
    return any(all((folder / f"{stem}{ext}").is_file() for stem in MODEL_FILES[:2]) for ext in (".txt", ".bin"))


def find_model_dir(path: str | os.PathLike) -> Path | None:
    """The COLMAP model folder at ``path``: ``path`` itself when it holds ``cameras`` and ``images``
    (``.txt`` or ``.bin``), else its only subfolder that does (``sparse/`` -> ``sparse/0``), else None.
    InputError when several subfolders hold models (the user must pick one)."""
    p = Path(path)
    if not p.is_dir():
        return None
    if _has_model(p):
        return p
    subs = sorted(d for d in p.iterdir() if d.is_dir() and _has_model(d))
    if len(subs) > 1:
        raise InputError(str(p), None, None, "holds several COLMAP models (" + ", ".join(d.name for d in subs)
                         + "); pass one of them to --poses")
    return subs[0] if subs else None


def colmap_intrinsics(model: str, params: np.ndarray, file: str, entry: str) -> tuple[np.ndarray, np.ndarray | None]:
    """``(K, distortion)`` of a COLMAP camera in our pixel convention: ``K`` 3x3 with the principal point
    moved by -0.5 px, ``distortion`` the OpenCV coefficients or None for a pinhole model."""
    p = [float(x) for x in params]
    if model == "SIMPLE_PINHOLE":  # f, cx, cy
        fx = fy = p[0]
        cx, cy, dist = p[1], p[2], None
    elif model == "PINHOLE":  # fx, fy, cx, cy
        fx, fy, cx, cy = p[:4]
        dist = None
    elif model == "SIMPLE_RADIAL":  # f, cx, cy, k
        fx = fy = p[0]
        cx, cy = p[1], p[2]
        dist = np.array([p[3], 0.0, 0.0, 0.0])
    elif model == "RADIAL":  # f, cx, cy, k1, k2
        fx = fy = p[0]
        cx, cy = p[1], p[2]
        dist = np.array([p[3], p[4], 0.0, 0.0])
    elif model == "OPENCV":  # fx, fy, cx, cy, k1, k2, p1, p2
        fx, fy, cx, cy = p[:4]
        dist = np.array(p[4:8])
    elif model == "FULL_OPENCV":  # fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6
        fx, fy, cx, cy = p[:4]
        dist = np.array(p[4:12])
    else:
        raise InputError(file, entry, "model", f"camera model {model} is not supported (supported: "
                         + ", ".join(PINHOLE_MODELS + DISTORTED_MODELS) + "); undistort the images with "
                         "`colmap image_undistorter` and pass the undistorted model")
    if not np.all(np.isfinite(p)):
        raise InputError(file, entry, "params", "must be finite numbers")
    if fx <= 0 or fy <= 0:
        raise InputError(file, entry, "params", f"focal lengths must be positive, got {fx:g}, {fy:g}")
    k = np.array([[fx, 0.0, cx - COLMAP_PIXEL_OFFSET], [0.0, fy, cy - COLMAP_PIXEL_OFFSET], [0.0, 0.0, 1.0]])
    if dist is not None and not np.any(dist):
        dist = None
    return k, dist


def _read_reconstruction(model_dir: Path):
    try:
        import pycolmap
    except ImportError:  # pragma: no cover - pycolmap is a dependency
        raise InputError(str(model_dir), None, None,
                         "reading a COLMAP model needs pycolmap (pip install pycolmap)") from None
    try:
        return pycolmap.Reconstruction(str(model_dir))
    except Exception as exc:  # pycolmap raises RuntimeError / ValueError with COLMAP's own message
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(str(model_dir), None, None, f"cannot be read as a COLMAP model ({first[:200]})") from None


def _model_file(model_dir: Path, stem: str) -> str:
    txt = model_dir / f"{stem}.txt"
    return str(txt if txt.is_file() else model_dir / f"{stem}.bin")


def load_colmap_poses(path: str | os.PathLike, views_dir: str | os.PathLike | None = None) -> ColmapPoses:
    """Read a COLMAP sparse model folder into posed cameras (see the module docstring for conventions).

    With ``views_dir``, each posed image's file must exist there. Raises :class:`InputError` naming the
    model file, the entry (``camera 2``, ``image 7``) and the field for any problem.
    """
    from .scene_io import image_path, normalize_image_name  # scene_io dispatches here: import late

    model_dir = find_model_dir(path)
    if model_dir is None:
        raise InputError(str(path), None, None, "is a folder but not a COLMAP sparse model (no cameras.txt/"
                         "images.txt or cameras.bin/images.bin); give poses.json, transforms.json or a COLMAP model")
    rec = _read_reconstruction(model_dir)
    cam_file, img_file = _model_file(model_dir, "cameras"), _model_file(model_dir, "images")
    intrinsics = {}
    for cid, c in rec.cameras.items():
        if int(c.width) <= 0 or int(c.height) <= 0:
            raise InputError(cam_file, f"camera {cid}", "width/height", f"must be positive, got {c.width}x{c.height}")
        intrinsics[cid] = (*colmap_intrinsics(c.model.name, np.asarray(c.params), cam_file, f"camera {cid}"),
                           int(c.width), int(c.height))
    cameras: dict[str, Camera] = {}
    unposed: list[str] = []
    for iid, im in sorted(rec.images.items(), key=lambda kv: kv[1].name):
        entry = f"image {iid}"
        name = normalize_image_name(im.name, img_file, entry, "name")
        if not im.has_pose:
            unposed.append(name)
            continue
        if name in cameras:
            raise InputError(img_file, entry, "name", f"{name!r} is listed twice")
        if im.camera_id not in intrinsics:
            raise InputError(img_file, entry, "camera_id", f"no camera {im.camera_id} in {cam_file}")
        if views_dir is not None and not image_path(views_dir, name).is_file():
            raise InputError(img_file, entry, "name", f"no file {name!r} in the views folder {str(views_dir)!r}")
        k, dist, w, h = intrinsics[im.camera_id]
        w2c = np.eye(4)
        w2c[:3, :] = np.asarray(im.cam_from_world().matrix(), float)
        u, _, vt = np.linalg.svd(w2c[:3, :3])  # pycolmap's quaternion is normalised to float precision only
        w2c[:3, :3] = u @ vt
        cameras[name] = Camera(k, w, h, invert_rigid(w2c), distortion=dist)
    if not cameras:
        raise InputError(img_file, None, None, "the COLMAP model has no image with a pose")
    return ColmapPoses(cameras, unposed, model_dir)


def save_colmap_text(folder: str | os.PathLike, cameras: dict[str, Camera]) -> None:
    """Write ``cameras`` as a COLMAP text model (``cameras.txt``, ``images.txt``, empty ``points3D.txt``):
    one PINHOLE camera per view (OPENCV when it carries 4 distortion coefficients, FULL_OPENCV with 8),
    principal points moved back by +0.5 px. Used to hand our scenes to COLMAP tools and by the tests."""
    from scipy.spatial.transform import Rotation

    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    cam_lines = ["# CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]"]
    img_lines = ["# IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME"]
    for i, (name, cam) in enumerate(cameras.items(), start=1):
        fx, fy = cam.K[0, 0], cam.K[1, 1]
        cx, cy = cam.K[0, 2] + COLMAP_PIXEL_OFFSET, cam.K[1, 2] + COLMAP_PIXEL_OFFSET
        dist = [] if cam.distortion is None else [float(x) for x in cam.distortion]
        model = {0: "PINHOLE", 4: "OPENCV", 8: "FULL_OPENCV"}[len(dist)]
        cam_lines.append(" ".join([str(i), model, str(cam.width), str(cam.height)]
                                  + [repr(float(v)) for v in (fx, fy, cx, cy, *dist)]))
        w2c = cam.world_to_camera
        qx, qy, qz, qw = Rotation.from_matrix(w2c[:3, :3]).as_quat()
        img_lines.append(" ".join([str(i)] + [repr(float(v)) for v in (qw, qx, qy, qz, *w2c[:3, 3])] + [str(i), name]))
        img_lines.append("")
    (out / "cameras.txt").write_text("\n".join(cam_lines) + "\n")
    (out / "images.txt").write_text("\n".join(img_lines) + "\n")
    (out / "points3D.txt").write_text("# empty: no 3D points\n")
