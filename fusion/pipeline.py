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
4. the shape prior (:class:`quadric_slam.graph.ShapePrior`, default: fruit).
   ``shape_prior_mode="auto"`` (default) puts it on objects seen in two views
   (whose ellipsoid the views fix only up to a one-parameter family) and, after
   the first solve, re-solves with it every object whose free solution is not
   plausible (radius ratio above ``ShapePrior.max_aspect``, or no longer
   projecting): a narrow baseline leaves the radius along the viewing direction
   almost free, and noise would flatten it into a disc. Objects the views fix
   keep their free (unbiased) solution, so exact ellipses stay exact.
   ``"always"`` puts the prior on every object; ``shape_prior=None`` turns it off.
   Measured (``scripts/eval_fusion.py --shape-prior-mode always``,
   ``results/fusion/prior_always.md``): with exact ellipses ``"always"`` costs a
   bias (wide views: 0.7-0.8 % size, 0.02-0.03 mm; narrow: 2-3 % size) that
   ``"auto"`` does not have (0.0000); with 1 px noise it helps (size error,
   wide 3.59 -> 3.40 % and 2.76 -> 2.67 %, narrow 12.4 -> 5.8 % and 7.5 -> 4.6 %),
   so ``"always"`` suits noisy detections of objects whose size the prior knows.
5. negative evidence (:mod:`fusion.negative_evidence`): a two-view object that projects into
   ``min_unexplained_misses`` (default 2) other views with no detection covering its place there is
   listed as unlocalized (two false detections that happen to fit). A detection of another object
   (one that passed the steps above) lying wholly behind it in that view does not cover it.
6. size consistency (:mod:`fusion.size_consistency`): a two-view object whose mean radius exceeds
   ``max_two_view_size_ratio`` (default 1.15) x the median of the objects fused from three or more
   detections, and which does not fit its two detections exactly, is listed as unlocalized
   (detections of two different fruit that happen to fit; objects of known ``object_id`` are not
   doubted, and do not count in the median).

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
from quadric_slam.graph import EllipseObservation, ShapePrior, refine_ellipsoids
from quadric_slam.scene_io import Detection

from .association import AssociationConfig, associate, ellipse_mean_radius, weak_detections
from .initialization import CameraStack, initialize_ellipsoid
from .negative_evidence import MIN_UNEXPLAINED_MISSES, unexplained_misses
from .size_consistency import MAX_TWO_VIEW_SIZE_RATIO, mean_radius, oversized_two_view_objects
from .shape_prior_option import DEFAULT_SHAPE_PRIOR, SHAPE_PRIOR_MODES, parse_shape_prior, shape_prior_arg  # noqa: F401

REFINE_BATCH_OBJECTS = 32  # objects per GTSAM graph when the camera poses are fixed
# Levenberg-Marquardt stops when an iteration lowers the error by less than this fraction. Near the
# optimum (where the closed form starts with noisy detections) GTSAM's 1e-6 spent 7 iterations for
# no change a user could see: on 3 factory scenes (10 views, 1 px noise) 1e-5 gives position 1.3636
# vs 1.3637 mm and size 2.718 vs 2.717 % in 30 % less time (1e-4: 2.715 % but 13.2 vs 12.5 % size on
# narrow-baseline fruit). Exact detections converge quadratically to zero error (the absolute
# tolerance), unaffected.
REFINE_RELATIVE_TOL = 1e-5
MAX_ACCEPTED_RMS_PX = 1e6
MAX_ASPECT = 8.0  # largest / smallest radius of a plausible object (fruit, cups: well under 3)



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
    shape_prior: ShapePrior | None = DEFAULT_SHAPE_PRIOR,
    shape_prior_mode: str = "auto",
    min_unexplained_misses: int | None = MIN_UNEXPLAINED_MISSES,
    max_two_view_size_ratio: float | None = MAX_TWO_VIEW_SIZE_RATIO,
    progress: bool = False,
) -> LocalizationResult:
    """Locate the objects seen in ``detections`` (image name -> detections) by ``cameras`` (image name -> Camera).

    ``min_views`` (>= 2): objects seen in fewer views are listed as unlocalized (the one views setting,
    ``localize --min-views``; the association itself builds every track seen in two or more views,
    ``fusion.association.MIN_TRACK_VIEWS``, so a stricter setting only filters its result).
    ``max_aspect``: a refined ellipsoid whose largest radius exceeds its smallest by
    more than this is implausible (a near-flat disc fitted to ellipses of different
    objects or to false detections) and is listed as unlocalized.
    ``use_sigma``: use the detections' ``sigma`` as their noise (else ``default_sigma_px``
    for every ellipse parameter). Images with no entry in ``detections`` count as
    views with no detections. A detection view not in ``cameras`` raises ``KeyError``
    (the command checks this as bad input first).
    ``shape_prior`` / ``shape_prior_mode``: see the module docstring (step 4).
    ``min_unexplained_misses``: a two-view object that projects, uncovered by any detection, into this
    many other views is listed as unlocalized (:mod:`fusion.negative_evidence`; None: never).
    ``max_two_view_size_ratio``: a two-view object whose mean radius exceeds this many times the median of
    the objects from three or more detections is listed as unlocalized (:mod:`fusion.size_consistency`;
    None: never).
    """
    if min_views < 2:
        raise ValueError(f"min_views must be at least 2, got {min_views}")
    if max_two_view_size_ratio is not None and not max_two_view_size_ratio >= 1:
        raise ValueError(f"max_two_view_size_ratio must be at least 1 (or None), got {max_two_view_size_ratio}")
    if shape_prior_mode not in SHAPE_PRIOR_MODES:
        raise ValueError(f"shape_prior_mode must be one of {SHAPE_PRIOR_MODES}, got {shape_prior_mode!r}")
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
    weak = [_weak_flags(ds, e, config) for ds, e in zip(dets, ellipses)]
    assoc = associate(cams, ellipses, ids if any((i >= 0).any() for i in ids) else None, config, progress=progress,
                      weak=weak)

    # unassigned detections, grouped by reason
    by_reason: dict[str, list[tuple[str, int]]] = {}
    for (view, d), reason in zip(assoc.unassigned, assoc.unassigned_reason):
        by_reason.setdefault(reason, []).append((names[view], d))
    result.unlocalized.extend(Unlocalized(refs, reason) for reason, refs in by_reason.items())

    # closed-form initialisation per object
    stack = CameraStack.of(cams)
    sizes = np.array([[c.width, c.height] for c in cams], float)
    initial: list[Ellipsoid] = []
    kept: list[int] = []
    taken_ids = {i for i in assoc.track_ids if i is not None}
    next_id = 0
    track_ids: list[int] = []
    for ti, track in enumerate(tqdm(assoc.tracks, desc="initialising", unit="object", file=sys.stderr,
                                    disable=not progress)):
        refs = [(names[v], d) for v, d in sorted(track.items())]
        if len(track) < min_views:
            result.unlocalized.append(Unlocalized(refs,
                                                  f"seen in {len(track)} view(s), fewer than --min-views {min_views}"))
            continue
        views_sorted = sorted(track)
        e = assoc.ellipsoids[ti] if ti < len(assoc.ellipsoids) else None  # the verification's fit, same solve
        if e is None:
            try:
                e = initialize_ellipsoid([cams[v] for v in views_sorted],
                                         np.stack([ellipses[v][track[v]] for v in views_sorted]),
                                         camera_stack=stack.take(views_sorted))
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
    solve = dict(refine_poses=refine_poses, default_sigma_px=default_sigma_px, compute_covariance=compute_covariance,
                 relative_error_tol=REFINE_RELATIVE_TOL)
    for start in tqdm(starts, desc="refining", unit="batch", file=sys.stderr, disable=not progress or len(starts) < 2):
        init_b, obs_b = initial[start:start + batch], observations[start:start + batch]
        flags = _first_pass_prior_flags(obs_b, shape_prior, shape_prior_mode)
        part = refine_ellipsoids(init_b, obs_b, dict(cameras), shape_prior=shape_prior, shape_prior_objects=flags,
                                 **solve)
        redo = sorted(_needs_prior(part, flags, shape_prior))
        ell_b, cov_b, rms_b = list(part.ellipsoids), list(part.covariances), list(part.reprojection_rms_px)
        if redo and refine_poses:  # one joint graph: solve it again with the prior on the redone objects too
            flags = [f or i in redo for i, f in enumerate(flags)]
            start_e = [_plausible_start(init_b[i], shape_prior) if i in redo else ell_b[i] for i in range(len(init_b))]
            part = refine_ellipsoids(start_e, obs_b, dict(cameras), shape_prior=shape_prior, shape_prior_objects=flags,
                                     **solve)
            ell_b, cov_b, rms_b = list(part.ellipsoids), list(part.covariances), list(part.reprojection_rms_px)
        elif redo:  # independent objects: re-solve only those
            again = refine_ellipsoids([_plausible_start(init_b[i], shape_prior) for i in redo],
                                      [obs_b[i] for i in redo], dict(cameras), shape_prior=shape_prior, **solve)
            for k, i in enumerate(redo):
                ell_b[i], cov_b[i], rms_b[i] = again.ellipsoids[k], again.covariances[k], again.reprojection_rms_px[k]
        refined_e += ell_b
        refined_cov += cov_b
        refined_rms += rms_b
        if refine_poses:
            result.camera_to_world.update({k: np.asarray(v, float) for k, v in part.camera_to_world.items()})
    rejection: list[str | None] = []
    for k in range(len(kept)):
        rms = float(refined_rms[k])
        radii = np.sort(refined_e[k].radii)
        if not np.isfinite(rms) or rms > MAX_ACCEPTED_RMS_PX:
            rejection.append("refinement failed: the ellipsoid no longer projects into all its views")
        elif radii[0] < radii[2] / max_aspect:
            rejection.append(f"implausible shape: radii {radii[2]:.3g}/{radii[0]:.3g} m, more than {max_aspect:g}:1 "
                             "(detections of different objects, or false detections, that happen to fit)")
        else:
            rejection.append(None)
    if max_two_view_size_ratio is not None:
        # a known association (object_id) is the caller's: only the geometric association's pairs are doubted
        accepted = [k for k, why in enumerate(rejection) if why is None and assoc.track_ids[kept[k]] is None]
        tracks_k = [assoc.tracks[kept[k]] for k in accepted]
        oversized, reference = oversized_two_view_objects(
            [refined_e[k] for k in accepted], [len(t) for t in tracks_k],
            [refined_rms[k] / _mean_apparent_radius(ellipses, t) for k, t in zip(accepted, tracks_k)],
            max_two_view_size_ratio)
        for k, flag in zip(accepted, oversized):
            if flag:
                ratio = mean_radius(refined_e[k]) / reference
                rejection[k] = (f"seen in 2 views, but {ratio:.2f} x the size of the objects seen in 3 or more (their "
                                f"median mean radius; the limit is {max_two_view_size_ratio:g}), and it does not fit "
                                "its two detections exactly: likely detections of two different objects that happen "
                                "to fit")
    near_depths = None
    if min_unexplained_misses is not None:
        near_depths = _near_depths(stack, [len(e) for e in ellipses], [assoc.tracks[ti] for ti in kept],
                                   [e for e, why in zip(refined_e, rejection) if why is None],
                                   [k for k, why in enumerate(rejection) if why is None])
    for k, ti in enumerate(kept):
        refs = [(names[v], d) for v, d in sorted(assoc.tracks[ti].items())]
        rms = float(refined_rms[k])
        if rejection[k] is not None:
            result.unlocalized.append(Unlocalized(refs, rejection[k]))
            continue
        if min_unexplained_misses is not None and len(refs) == 2:
            missed = unexplained_misses(refined_e[k], stack, sizes, ellipses, set(assoc.tracks[ti]), near_depths)
            if len(missed) >= min_unexplained_misses:
                result.unlocalized.append(Unlocalized(
                    refs, f"seen in 2 views, but not detected where it projects in {len(missed)} others "
                          f"({', '.join(names[v] for v in missed)}) with no detection covering it there "
                          "(likely false detections that happen to fit)"))
                continue
        result.objects.append(LocalizedObject(
            id=track_ids[k], ellipsoid=refined_e[k], views=[r[0] for r in refs], detections=refs,
            reprojection_rms_px=rms, covariance=refined_cov[k]))
    result.objects.sort(key=lambda o: o.id)
    n_un = sum(len(u.detections) for u in result.unlocalized)
    if n_un:
        result.warnings.append(f"{n_un} of {result.n_detections} detections could not be localized (see 'unlocalized')")
    return result


def _mean_apparent_radius(ellipses: list[np.ndarray], track: dict[int, int]) -> float:
    """The mean ``sqrt(a b)`` (pixels) of a track's detections ``ellipses[view][index]``."""
    return float(np.mean(ellipse_mean_radius(np.stack([ellipses[v][d] for v, d in track.items()]))))


def _near_depths(stack: CameraStack, n_detections: list[int], tracks: list[dict[int, int]],
                 objects: list[Ellipsoid], which: list[int]) -> list[np.ndarray]:
    """Per view, the camera depth (m) of the near side of the object each detection belongs to: the centre's
    depth less the largest radius; NaN for detections of no object (``objects[i]`` is the ellipsoid of
    ``tracks[which[i]]``). The depth rule of :func:`fusion.negative_evidence.unexplained_misses`."""
    out = [np.full(n, np.nan) for n in n_detections]
    if not objects:
        return out
    near = stack.depths(np.stack([o.center for o in objects])) - np.array([np.max(o.radii) for o in objects])  # (V, K)
    for i, k in enumerate(which):
        for v, d in tracks[k].items():
            out[v][d] = near[v, i]
    return out


def _first_pass_prior_flags(observations: list[list[EllipseObservation]], prior: ShapePrior | None,
                            mode: str) -> list[bool]:
    """Which objects carry the shape prior in the first solve: all (``"always"``), or those seen in two views."""
    if prior is None:
        return [False] * len(observations)
    if mode == "always":
        return [True] * len(observations)
    return [len(obs) <= 2 for obs in observations]


def _needs_prior(part, flags: list[bool], prior: ShapePrior | None) -> set[int]:
    """Objects solved without the prior whose solution is implausible (``prior.plausible``) or no longer projects."""
    if prior is None:
        return set()
    return {i for i, (e, rms, f) in enumerate(zip(part.ellipsoids, part.reprojection_rms_px, flags))
            if not f and (not prior.plausible(e.radii) or not np.isfinite(rms))}


def _plausible_start(e: Ellipsoid, prior: ShapePrior) -> Ellipsoid:
    """``e`` itself if its radii are plausible, else a sphere at its centre with its geometric-mean radius
    (clamped to the prior's 2-sigma size range): the start of a re-solve with the shape prior."""
    if prior.plausible(e.radii):
        return e
    r = np.asarray(e.radii, float)
    g = float(np.exp(np.mean(np.log(np.maximum(r, 1e-12)))))
    lo, hi = prior.radius_m * np.exp(-2 * prior.size_sigma), prior.radius_m * np.exp(2 * prior.size_sigma)
    return Ellipsoid(e.center, np.full(3, float(np.clip(g, lo, hi))), np.eye(3))


def _weak_flags(dets: Sequence[Detection], ellipses: np.ndarray, config: AssociationConfig) -> np.ndarray:
    """Weak flags of one view's detections (:func:`fusion.association.weak_detections`; no score / sigma: not weak)."""
    scores = np.array([np.nan if d.score is None else float(d.score) for d in dets], float)
    sigmas = np.array([np.full(5, np.nan) if d.sigma is None else np.asarray(d.sigma, float) for d in dets],
                      float).reshape(-1, 5)
    return weak_detections(scores, sigmas, ellipses, config)
