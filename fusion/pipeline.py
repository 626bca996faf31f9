"""The multi-view pipeline as a Python API: detections + cameras -> 3D ellipsoids.

``localize_detections(cameras, detections)`` runs, in order:

1. cross-view association (:func:`fusion.association.associate`; known
   ``object_id`` values are used as is);
2. the closed-form dual-quadric initialisation of each associated object
   (:func:`fusion.initialization.initialize_ellipsoid`);
3. the GTSAM refinement (:func:`quadric_slam.graph.refine_ellipsoids`): with
   ``refine_poses`` one joint graph of all objects and the camera poses; with
   fixed poses the objects are independent and are refined in batches of
   ``REFINE_BATCH_OBJECTS`` (same optimum, cost linear in the number of objects).

Nothing here reads or writes files; :mod:`fusion.localize` is the command
around it. Units: metres, pixels, radians.
"""
from __future__ import annotations

import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from tqdm import tqdm

from quadric_slam.camera import Camera
from quadric_slam.ellipsoid import Ellipsoid
from quadric_slam.errors import GeometryError
from quadric_slam.graph import EllipseObservation, refine_ellipsoids
from quadric_slam.scene_io import Detection

from .association import AssociationConfig, associate
from .initialization import initialize_ellipsoid

REFINE_BATCH_OBJECTS = 32  # objects per GTSAM graph when the camera poses are fixed
MAX_ACCEPTED_RMS_PX = 1e6
MAX_ASPECT = 8.0  # largest / smallest radius of a plausible object (fruit, cups: well under 3)  # an object whose refined ellipsoid no longer projects (rms inf/nan) is not reported


@dataclass
class LocalizedObject:
    """One object: its ellipsoid, the images it was seen in and its ``(image, index)`` detections."""

    id: int
    ellipsoid: Ellipsoid
    views: list[str]
    detections: list[tuple[str, int]]
    reprojection_rms_px: float
    covariance: np.ndarray | None = None


@dataclass
class Unlocalized:
    """Detections that gave no object, and why."""

    detections: list[tuple[str, int]]
    reason: str


@dataclass
class LocalizationResult:
    objects: list[LocalizedObject] = field(default_factory=list)
    unlocalized: list[Unlocalized] = field(default_factory=list)
    camera_to_world: dict[str, np.ndarray] = field(default_factory=dict)
    """The camera poses after refinement (the input poses unless ``refine_poses``)."""
    warnings: list[str] = field(default_factory=list)
    n_detections: int = 0


def localize_detections(
    cameras: Mapping[str, Camera],
    detections: Mapping[str, Sequence[Detection]],
    *,
    min_views: int = 2,
    use_sigma: bool = True,
    refine_poses: bool = False,
    default_sigma_px: float = 1.0,
    compute_covariance: bool = True,
    association: AssociationConfig | None = None,
    max_aspect: float = MAX_ASPECT,
    progress: bool = False,
) -> LocalizationResult:
    """Locate the objects seen in ``detections`` (image name -> detections) by ``cameras`` (image name -> Camera).

    ``min_views`` (>= 2): objects seen in fewer views are listed as unlocalized.
    ``max_aspect``: a refined ellipsoid whose largest radius exceeds its smallest by
    more than this is implausible (a near-flat disc fitted to ellipses of different
    objects or to false detections) and is listed as unlocalized.
    ``use_sigma``: use the detections' ``sigma`` as their noise (else ``default_sigma_px``
    for every ellipse parameter). Images with no entry in ``detections`` count as
    views with no detections. A detection view not in ``cameras`` raises ``KeyError``
    (the command checks this as bad input first).
    """
    if min_views < 2:
        raise ValueError(f"min_views must be at least 2, got {min_views}")
    for name in detections:
        if name not in cameras:
            raise KeyError(f"detections name image {name!r}, which has no camera")
    names = list(cameras)
    cams = [cameras[n] for n in names]
    dets = [list(detections.get(n, ())) for n in names]
    ellipses = [np.array([d.ellipse for d in ds], float).reshape(-1, 5) for ds in dets]
    ids = [np.array([-1 if d.object_id is None else d.object_id for d in ds], np.int64) for ds in dets]
    result = LocalizationResult(camera_to_world={n: c.camera_to_world.copy() for n, c in cameras.items()})
    result.n_detections = sum(len(d) for d in dets)
    if result.n_detections == 0:
        result.warnings.append("no detections in any view: nothing to localize")
        return result

    config = association or AssociationConfig()
    assoc = associate(cams, ellipses, ids if any((i >= 0).any() for i in ids) else None, config, progress=progress)

    # unassigned detections, grouped by reason
    by_reason: dict[str, list[tuple[str, int]]] = {}
    for (view, d), reason in zip(assoc.unassigned, assoc.unassigned_reason):
        by_reason.setdefault(reason, []).append((names[view], d))
    result.unlocalized.extend(Unlocalized(refs, reason) for reason, refs in by_reason.items())

    # closed-form initialisation per object
    initial: list[Ellipsoid] = []
    kept: list[int] = []
    taken_ids = {i for i in assoc.track_ids if i is not None}
    next_id = 0
    track_ids: list[int] = []
    for ti, track in enumerate(tqdm(assoc.tracks, desc="initialising", unit="object", file=sys.stderr, disable=not progress)):
        refs = [(names[v], d) for v, d in sorted(track.items())]
        if len(track) < min_views:
            result.unlocalized.append(Unlocalized(refs, f"seen in {len(track)} view(s), fewer than --min-views {min_views}"))
            continue
        views_sorted = sorted(track)
        try:
            e = initialize_ellipsoid([cams[v] for v in views_sorted], np.stack([ellipses[v][track[v]] for v in views_sorted]))
        except GeometryError as exc:
            result.unlocalized.append(Unlocalized(refs, f"initialisation failed: {exc}"))
            continue
        initial.append(e)
        kept.append(ti)
        oid = assoc.track_ids[ti]
        if oid is None:
            while next_id in taken_ids:
                next_id += 1
            oid = next_id
            taken_ids.add(oid)
        track_ids.append(int(oid))
    if not initial:
        result.warnings.append("no object was seen consistently in enough views: nothing localized")
        return result

    observations = []
    for ti in kept:
        obs = []
        for v, d in sorted(assoc.tracks[ti].items()):
            det = dets[v][d]
            sigma = det.sigma if (use_sigma and det.sigma is not None) else None
            obs.append(EllipseObservation(view=names[v], ellipse=np.asarray(det.ellipse, float), sigma=sigma))
        observations.append(obs)
    if progress:
        print(f"refining {len(initial)} objects from {sum(len(o) for o in observations)} detections", file=sys.stderr)
    # Without pose refinement the objects share no variable: refining them in batches gives the same
    # optimum and keeps the cost linear in the number of objects (one big graph grows faster).
    batch = len(initial) if refine_poses else REFINE_BATCH_OBJECTS
    refined_e, refined_cov, refined_rms = [], [], []
    starts = range(0, len(initial), batch)
    for start in tqdm(starts, desc="refining", unit="batch", file=sys.stderr, disable=not progress or len(starts) < 2):
        part = refine_ellipsoids(initial[start:start + batch], observations[start:start + batch], dict(cameras),
                                 refine_poses=refine_poses, default_sigma_px=default_sigma_px,
                                 compute_covariance=compute_covariance)
        refined_e += part.ellipsoids
        refined_cov += part.covariances
        refined_rms += part.reprojection_rms_px
        if refine_poses:
            result.camera_to_world.update({k: np.asarray(v, float) for k, v in part.camera_to_world.items()})
    for k, ti in enumerate(kept):
        refs = [(names[v], d) for v, d in sorted(assoc.tracks[ti].items())]
        rms = float(refined_rms[k])
        if not np.isfinite(rms) or rms > MAX_ACCEPTED_RMS_PX:
            result.unlocalized.append(Unlocalized(refs, "refinement failed: the ellipsoid no longer projects into all its views"))
            continue
        radii = np.sort(refined_e[k].radii)
        if radii[0] < radii[2] / max_aspect:
            result.unlocalized.append(Unlocalized(
                refs, f"implausible shape: radii {radii[2]:.3g}/{radii[0]:.3g} m, more than {max_aspect:g}:1 "
                      "(detections of different objects, or false detections, that happen to fit)"))
            continue
        result.objects.append(LocalizedObject(
            id=track_ids[k], ellipsoid=refined_e[k], views=[r[0] for r in refs], detections=refs,
            reprojection_rms_px=rms, covariance=refined_cov[k]))
    result.objects.sort(key=lambda o: o.id)
    n_un = sum(len(u.detections) for u in result.unlocalized)
    if n_un:
        result.warnings.append(f"{n_un} of {result.n_detections} detections could not be localized (see 'unlocalized')")
    return result
