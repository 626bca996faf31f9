"""Rerun logging of the core types: posed cameras with their images, ellipse detections, ellipsoids.

Entity layout (all static, no timeline):

- ``world``: right-handed, Z up (``rr.ViewCoordinates.RIGHT_HAND_Z_UP``).
- ``world/cameras/<view>``: ``rr.Transform3D`` (the pose ``camera_to_world``) and
  ``rr.Pinhole`` (K, resolution, ``camera_xyz=RDF``: OpenCV axes).
- ``world/cameras/<view>/image``: ``rr.Image`` (RGB).
- ``world/cameras/<view>/image/detections``: ``rr.LineStrips2D``, one closed
  rotated ellipse per detection, labelled with its score.
- ``world/ellipsoids``: the estimates, ``rr.Ellipsoids3D`` solid, coloured per object.
- ``world/ground_truth``: the ground truth as a wireframe.

``<view>`` is the image name with every character outside ``[A-Za-z0-9_-]``
replaced by ``_`` (see :func:`view_entity_name`). The default blueprint puts
the 3D view beside a grid of the camera images (:func:`default_blueprint`).
"""
from __future__ import annotations

import colorsys
import re
from collections.abc import Mapping, Sequence

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from scipy.spatial.transform import Rotation

from .camera import Camera
from .ellipse import sample_ellipse_points
from .ellipsoid import Ellipsoid

APPLICATION_ID = "ellipse_rcnn_3d"
CAMERAS_ROOT = "world/cameras"
ELLIPSOIDS_ENTITY = "world/ellipsoids"
GROUND_TRUTH_ENTITY = "world/ground_truth"
ELLIPSE_POINTS = 64
MAX_GRID_VIEWS = 12  # more views than this: the image grid shows the first MAX_GRID_VIEWS


def view_entity_name(image_name: str) -> str:
    """A safe entity-path part for an image name (``view_000.png`` -> ``view_000_png``)."""
    return re.sub(r"[^A-Za-z0-9_\-]", "_", image_name)


def camera_entity(image_name: str) -> str:
    return f"{CAMERAS_ROOT}/{view_entity_name(image_name)}"


def object_colors(ids: Sequence[int]) -> np.ndarray:
    """Distinct RGB colours (uint8, (N, 3)) per object id (golden-ratio hues)."""
    out = np.zeros((len(ids), 3), np.uint8)
    for k, i in enumerate(ids):
        r, g, b = colorsys.hsv_to_rgb((0.11 + 0.618034 * int(i)) % 1.0, 0.65, 0.95)
        out[k] = (int(255 * r), int(255 * g), int(255 * b))
    return out


def new_recording(recording_id: str | None = None) -> rr.RecordingStream:
    """One recording per run: ``rr.RecordingStream("ellipse_rcnn_3d")``."""
    return rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)


def framing_eye(cameras: Sequence[Camera], target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An eye position and look target for the 3D view: from the cameras' side, above, at 1.6 x their distance."""
    target = np.asarray(target, float)
    offsets = np.stack([c.center for c in cameras]) - target
    dist = float(np.mean(np.linalg.norm(offsets, axis=1)))
    direction = offsets.mean(axis=0)
    if np.linalg.norm(direction) < 0.3 * dist:  # cameras all around: look from the first one's side
        direction = offsets[0]
    direction = direction / max(np.linalg.norm(direction), 1e-12) + np.array([0.0, 0.0, 0.6])
    return target + 1.6 * dist * direction / np.linalg.norm(direction), target


def default_blueprint(image_names: Sequence[str], eye: tuple[np.ndarray, np.ndarray] | None = None) -> rrb.Blueprint:
    """3D view on the left, a grid of the camera images (with their detections) on the right.

    ``eye``: optional ``(position, look_target)`` of the 3D view's camera (world, metres; Z up).
    """
    views = [rrb.Spatial2DView(origin=camera_entity(n), name=n) for n in list(image_names)[:MAX_GRID_VIEWS]]
    eye_controls = None
    if eye is not None:
        eye_controls = rrb.archetypes.EyeControls3D(position=eye[0], look_target=eye[1], eye_up=[0.0, 0.0, 1.0])
    main = rrb.Spatial3DView(origin="world", name="3D", eye_controls=eye_controls)
    if not views:
        return rrb.Blueprint(main, collapse_panels=True)
    return rrb.Blueprint(rrb.Horizontal(main, rrb.Grid(*views), column_shares=[3, 2]), collapse_panels=True)


def log_world(rec: rr.RecordingStream) -> None:
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)


def log_camera(rec: rr.RecordingStream, image_name: str, camera: Camera, image: np.ndarray | None = None) -> None:
    """The camera's pose and pinhole at ``world/cameras/<view>``, its image under ``.../image``."""
    ent = camera_entity(image_name)
    c2w = camera.camera_to_world
    rec.log(ent, rr.Transform3D(translation=c2w[:3, 3], mat3x3=c2w[:3, :3]), static=True)
    rec.log(ent, rr.Pinhole(image_from_camera=camera.K, resolution=[camera.width, camera.height],
                            camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.12), static=True)
    if image is not None:
        rec.log(f"{ent}/image", rr.Image(np.asarray(image)), static=True)


def log_detections(rec: rr.RecordingStream, image_name: str, ellipses: np.ndarray, scores: Sequence[float | None] | None = None,
                   colors: np.ndarray | None = None, entity: str = "detections") -> None:
    """Closed rotated ellipses ``(N, 5)`` (pixels) under ``world/cameras/<view>/image/<entity>``, labelled with scores."""
    e = np.asarray(ellipses, float).reshape(-1, 5)
    ent = f"{camera_entity(image_name)}/image/{entity}"
    if len(e) == 0:
        rec.log(ent, rr.Clear(recursive=False), static=True)
        return
    pts = sample_ellipse_points(e, ELLIPSE_POINTS)
    pts = np.concatenate([pts, pts[:, :1]], axis=1)  # closed strips
    labels = None
    if scores is not None:
        labels = [f"{s:.2f}" if s is not None else "" for s in scores]
    rec.log(ent, rr.LineStrips2D(list(pts), radii=rr.components.Radius.ui_points(1.5), colors=colors if colors is not None else [255, 60, 60],
                                 labels=labels, show_labels=False), static=True)


def _quaternions(ellipsoids: Sequence[Ellipsoid]) -> np.ndarray:
    return Rotation.from_matrix(np.stack([e.rotation for e in ellipsoids])).as_quat()  # (N, 4) xyzw


def log_ellipsoids(rec: rr.RecordingStream, entity: str, ellipsoids: Sequence[Ellipsoid], ids: Sequence[int],
                   labels: Sequence[str] | None = None, solid: bool = True, colors: np.ndarray | None = None) -> None:
    """``rr.Ellipsoids3D`` (half sizes = radii, centres, quaternions from the rotations), solid or wireframe."""
    if not ellipsoids:
        return
    fill = rr.components.FillMode.Solid if solid else rr.components.FillMode.MajorWireframe
    rec.log(entity, rr.Ellipsoids3D(
        half_sizes=np.stack([e.radii for e in ellipsoids]),
        centers=np.stack([e.center for e in ellipsoids]),
        quaternions=[rr.Quaternion(xyzw=q) for q in _quaternions(ellipsoids)],
        colors=object_colors(ids) if colors is None else colors,
        fill_mode=fill, labels=list(labels) if labels is not None else [str(i) for i in ids],
        show_labels=False, line_radii=0.0015), static=True)


def log_scene(
    rec: rr.RecordingStream,
    cameras: Mapping[str, Camera],
    images: Mapping[str, np.ndarray | None] | None,
    detections: Mapping[str, tuple[np.ndarray, Sequence[float | None] | None]],
    estimates: Sequence[Ellipsoid] = (),
    estimate_ids: Sequence[int] = (),
    estimate_labels: Sequence[str] | None = None,
    ground_truth: Sequence[Ellipsoid] = (),
    ground_truth_ids: Sequence[int] = (),
    ground_truth_labels: Sequence[str] | None = None,
) -> None:
    """Log a whole localisation run: cameras, images, detections (ellipses, scores), estimates and ground truth."""
    log_world(rec)
    for name, cam in cameras.items():
        log_camera(rec, name, cam, None if images is None else images.get(name))
    for name, (ellipses, scores) in detections.items():
        log_detections(rec, name, ellipses, scores)
    log_ellipsoids(rec, ELLIPSOIDS_ENTITY, list(estimates), list(estimate_ids), estimate_labels, solid=True)
    if ground_truth:
        log_ellipsoids(rec, GROUND_TRUTH_ENTITY, list(ground_truth), list(ground_truth_ids), ground_truth_labels,
                       solid=False, colors=np.tile(np.array([[40, 220, 90]], np.uint8), (len(ground_truth), 1)))
