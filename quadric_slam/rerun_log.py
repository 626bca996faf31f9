"""Rerun logging of the core types: posed cameras with their images, ellipse detections, ellipsoids.

Entity layout (all static, no timeline):

- ``world``: right-handed, Z up (``rr.ViewCoordinates.RIGHT_HAND_Z_UP``).
- ``world/cameras/<view>``: ``rr.Transform3D`` (the pose ``camera_to_world``) and
  ``rr.Pinhole`` (K, resolution, ``camera_xyz=RDF``: OpenCV axes).
- ``world/cameras/<view>/image``: ``rr.Image`` (RGB).
- ``world/cameras/<view>/image/detections``: ``rr.LineStrips2D``, one closed
  rotated ellipse per detection. With the association known, each ellipse has
  its 3D object's colour (:func:`object_colors`, as the ellipsoids and the
  ``.ply``) and the label ``#<id>``; a detection that gave no object is grey.
  Low scores are dimmed: transparent and thinner (:func:`score_weights`).
- ``world/ellipsoids``: the estimates, ``rr.Ellipsoids3D`` solid, coloured per object.
- ``world/ground_truth``: the ground truth as a wireframe.
- ``report``: the per-fruit table and summary (``report.md``) as a markdown ``rr.TextDocument``.

``<view>`` is the image name with every character outside ``[A-Za-z0-9_-]``
replaced by ``_`` (see :func:`view_entity_name`). The default blueprint puts
a grid of the camera images beside the 3D view, with the fruit table below the
3D view (:func:`default_blueprint`). The estimates' ``#<id>`` labels are shown.
"""
from __future__ import annotations

import re
from collections.abc import Mapping, Sequence

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from scipy.spatial.transform import Rotation

from .camera import Camera
from .ellipse import sample_ellipse_points
from .ellipsoid import Ellipsoid
from .object_colors import object_colors

APPLICATION_ID = "ellipse_rcnn_3d"
CAMERAS_ROOT = "world/cameras"
ELLIPSOIDS_ENTITY = "world/ellipsoids"
GROUND_TRUTH_ENTITY = "world/ground_truth"
REPORT_ENTITY = "report"
ELLIPSE_POINTS = 64
DETECTION_COLOR = (255, 60, 60)  # detections logged without an association
UNLOCALIZED_COLOR = (190, 190, 190)  # detections that gave no object
FULL_SCORE = 0.8  # detections scoring at least this are drawn at full strength
MIN_WEIGHT = 0.3  # the strength of a detection scoring 0
LINE_POINTS = (1.0, 2.0)  # 2D line radius in UI points at strength 0 and 1
EYE_DISTANCE = 1.6  # the 3D view's eye, in units of the cameras' mean distance to the objects
MAX_GRID_VIEWS = 12  # more views than this: the image grid shows the first MAX_GRID_VIEWS


def view_entity_name(image_name: str) -> str:
    """A safe entity-path part for an image name (``view_000.png`` -> ``view_000_png``)."""
    return re.sub(r"[^A-Za-z0-9_\-]", "_", image_name)


def camera_entity(image_name: str) -> str:
    return f"{CAMERAS_ROOT}/{view_entity_name(image_name)}"


def detection_object_ids(n_per_view: Mapping[str, int],
                         object_detections: Mapping[int, Sequence[tuple[str, int]]]) -> dict[str, list[int | None]]:
    """Per view, the object id of each detection (None: it gave no object).

    ``n_per_view``: image name -> number of detections; ``object_detections``: object id -> its
    ``(image, detection index)`` pairs (``ellipsoids.json`` ``detections``).
    """
    ids: dict[str, list[int | None]] = {name: [None] * int(n) for name, n in n_per_view.items()}
    for obj, refs in object_detections.items():
        for name, k in refs:
            ids[name][int(k)] = int(obj)
    return ids


def score_weights(scores: Sequence[float | None]) -> np.ndarray:
    """Drawing strength in [MIN_WEIGHT, 1] per detection: 1 at ``FULL_SCORE`` or above (or without a score),
    falling linearly to ``MIN_WEIGHT`` at score 0."""
    s = np.array([FULL_SCORE if v is None else float(v) for v in scores], float)
    return MIN_WEIGHT + (1.0 - MIN_WEIGHT) * np.clip(s / FULL_SCORE, 0.0, 1.0)


def detection_colors(object_ids: Sequence[int | None], scores: Sequence[float | None] | None = None) -> np.ndarray:
    """RGBA (uint8, (N, 4)) per detection: its object's :func:`object_colors` colour, ``UNLOCALIZED_COLOR``
    for None; the alpha is 255 times :func:`score_weights` (low scores dimmed)."""
    n = len(object_ids)
    rgb = np.tile(np.array(UNLOCALIZED_COLOR, np.uint8), (n, 1))
    known = [k for k, i in enumerate(object_ids) if i is not None]
    if known:
        rgb[known] = object_colors([object_ids[k] for k in known])
    weights = score_weights([None] * n if scores is None else scores)
    return np.concatenate([rgb, np.round(255 * weights).astype(np.uint8)[:, None]], axis=1)


def detection_labels(object_ids: Sequence[int | None]) -> list[str]:
    """``#<id>`` per detection of an object, empty for a detection that gave no object."""
    return ["" if i is None else f"#{i}" for i in object_ids]


def new_recording(recording_id: str | None = None) -> rr.RecordingStream:
    """One recording per run: ``rr.RecordingStream("ellipse_rcnn_3d")``."""
    return rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)


def framing_eye(cameras: Sequence[Camera], target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An eye position and look target for the 3D view: from the cameras' side, above, at EYE_DISTANCE x their
    distance."""
    target = np.asarray(target, float)
    offsets = np.stack([c.center for c in cameras]) - target
    dist = float(np.mean(np.linalg.norm(offsets, axis=1)))
    direction = offsets.mean(axis=0)
    if np.linalg.norm(direction) < 0.3 * dist:  # cameras all around: look from the first one's side
        direction = offsets[0]
    direction = direction / max(np.linalg.norm(direction), 1e-12) + np.array([0.0, 0.0, 0.6])
    return target + EYE_DISTANCE * dist * direction / np.linalg.norm(direction), target


def default_blueprint(image_names: Sequence[str], eye: tuple[np.ndarray, np.ndarray] | None = None,
                      report: bool = False) -> rrb.Blueprint:
    """A grid of the camera images (with their detections) on the left, the 3D view on the right and, with
    ``report``, the fruit table (``REPORT_ENTITY``) below the 3D view. (The viewer's notifications open
    over the top right corner, where the 3D view has empty space.)

    ``eye``: optional ``(position, look_target)`` of the 3D view's camera (world, metres; Z up).
    """
    views = [rrb.Spatial2DView(origin=camera_entity(n), name=n) for n in list(image_names)[:MAX_GRID_VIEWS]]
    eye_controls = None
    if eye is not None:
        eye_controls = rrb.archetypes.EyeControls3D(position=eye[0], look_target=eye[1], eye_up=[0.0, 0.0, 1.0])
    right = rrb.Spatial3DView(origin="world", name="3D", eye_controls=eye_controls)
    if report:
        right = rrb.Vertical(right, rrb.TextDocumentView(origin=REPORT_ENTITY, name="Fruit table"), row_shares=[1, 1])
    if not views:
        return rrb.Blueprint(right, collapse_panels=True)
    return rrb.Blueprint(rrb.Horizontal(rrb.Grid(*views), right, column_shares=[2, 3]), collapse_panels=True)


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


def line_radii(scores: Sequence[float | None]) -> np.ndarray:
    """2D line radius per detection in UI points: ``LINE_POINTS[1]`` at full strength, thinner as the score falls."""
    t = (score_weights(scores) - MIN_WEIGHT) / (1.0 - MIN_WEIGHT)
    return LINE_POINTS[0] + (LINE_POINTS[1] - LINE_POINTS[0]) * t


def _score_labels(scores: Sequence[float | None]) -> list[str]:
    return [f"{s:.2f}" if s is not None else "" for s in scores]


def log_detections(rec: rr.RecordingStream, image_name: str, ellipses: np.ndarray,
                   scores: Sequence[float | None] | None = None, object_ids: Sequence[int | None] | None = None,
                   entity: str = "detections") -> None:
    """Closed rotated ellipses ``(N, 5)`` (pixels) under ``world/cameras/<view>/image/<entity>``.

    With ``object_ids`` (per detection; None: it gave no object) each is drawn in its object's colour,
    grey without one, and labelled ``#<id>`` (:func:`detection_colors`, :func:`detection_labels`);
    without, in ``DETECTION_COLOR``, labelled with its score. Low scores are dimmed and thinner.
    """
    e = np.asarray(ellipses, float).reshape(-1, 5)
    ent = f"{camera_entity(image_name)}/image/{entity}"
    if len(e) == 0:
        rec.log(ent, rr.Clear(recursive=False), static=True)
        return
    pts = sample_ellipse_points(e, ELLIPSE_POINTS)
    pts = np.concatenate([pts, pts[:, :1]], axis=1)  # closed strips
    scores = [None] * len(e) if scores is None else list(scores)
    if object_ids is None:
        colors = detection_colors([None] * len(e), scores)
        colors[:, :3] = DETECTION_COLOR
        labels = _score_labels(scores)
    else:
        colors, labels = detection_colors(object_ids, scores), detection_labels(object_ids)
    # one (N, P, 2) array: rerun's numpy fast path (a list of strips is converted strip by strip)
    strips = np.ascontiguousarray(pts, dtype=np.float32)
    rec.log(ent, rr.LineStrips2D(strips, radii=rr.components.Radius.ui_points(line_radii(scores)), colors=colors,
                                 labels=labels, show_labels=True), static=True)


def log_report(rec: rr.RecordingStream, markdown: str) -> None:
    """The fruit table and summary (markdown) as an ``rr.TextDocument`` at ``REPORT_ENTITY``."""
    rec.log(REPORT_ENTITY, rr.TextDocument(markdown, media_type=rr.MediaType.MARKDOWN), static=True)


def _quaternions(ellipsoids: Sequence[Ellipsoid]) -> np.ndarray:
    return Rotation.from_matrix(np.stack([e.rotation for e in ellipsoids])).as_quat()  # (N, 4) xyzw


def log_ellipsoids(rec: rr.RecordingStream, entity: str, ellipsoids: Sequence[Ellipsoid], ids: Sequence[int],
                   labels: Sequence[str] | None = None, solid: bool = True, colors: np.ndarray | None = None,
                   show_labels: bool = False) -> None:
    """``rr.Ellipsoids3D`` (half sizes = radii, centres, quaternions from the rotations), solid or wireframe;
    labels (default ``#<id>``) shown in the view with ``show_labels``, else on hover."""
    if not ellipsoids:
        return
    fill = rr.components.FillMode.Solid if solid else rr.components.FillMode.MajorWireframe
    rec.log(entity, rr.Ellipsoids3D(
        half_sizes=np.stack([e.radii for e in ellipsoids]),
        centers=np.stack([e.center for e in ellipsoids]),
        quaternions=[rr.Quaternion(xyzw=q) for q in _quaternions(ellipsoids)],
        colors=object_colors(ids) if colors is None else colors,
        fill_mode=fill, labels=list(labels) if labels is not None else [f"#{i}" for i in ids],
        show_labels=show_labels, line_radii=0.0015), static=True)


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
    detection_ids: Mapping[str, Sequence[int | None]] | None = None,
    report_markdown: str | None = None,
) -> None:
    """Log a whole localisation run: cameras, images, detections (ellipses, scores), estimates and ground truth.

    ``detection_ids``: per view, the object id of each detection (None: no object; see
    :func:`detection_object_ids`), which colours and labels the 2D ellipses; ``report_markdown``: the
    fruit table, logged with :func:`log_report`.
    """
    log_world(rec)
    for name, cam in cameras.items():
        log_camera(rec, name, cam, None if images is None else images.get(name))
    for name, (ellipses, scores) in detections.items():
        log_detections(rec, name, ellipses, scores, None if detection_ids is None else detection_ids[name])
    if report_markdown is not None:
        log_report(rec, report_markdown)
    log_ellipsoids(rec, ELLIPSOIDS_ENTITY, list(estimates), list(estimate_ids), estimate_labels, solid=True,
                   show_labels=True)
    if ground_truth:
        log_ellipsoids(rec, GROUND_TRUTH_ENTITY, list(ground_truth), list(ground_truth_ids), ground_truth_labels,
                       solid=False, colors=np.tile(np.array([[40, 220, 90]], np.uint8), (len(ground_truth), 1)))
