"""Cross-view association: group ellipse detections of several posed views into objects.

Only the camera poses and the ellipses are used (no appearance). The method:

1. **Pair tests** (vectorised over all candidate pairs of views i and j): the
   candidates are the detections of view j within an angular window of each
   detection's epipolar plane (sorted by the plane's angle about the baseline,
   binary search: no N_i x N_j matrix). The viewing rays through the two
   ellipse centres must pass close to each other (the epipolar gate, measured
   in 3D as the rays' closest distance relative to the object size), meet in
   front of both cameras, and the object radii implied by the two ellipse sizes
   at the two depths must agree (size consistency).
2. **Sphere hypotheses**: every pair that passes gives a sphere (centre
   triangulated from the two ellipse centres, radius from the ellipse sizes and
   depths). The sphere is projected exactly (``C* = P Q* P^T``) and the centre
   and radius corrected for the perspective shift of the ellipse centre.
3. **Verification in every view**: each hypothesis is projected into all views
   and compared with that view's detections near its predicted centre (a k-d
   tree query) by the cost ``|c_obs - c_pred| / s_pred + |log(s_obs / s_pred)|``
   with ``s = sqrt(a b)`` (the ellipse's mean radius, pixels). Matches under
   ``max_match_cost`` support the hypothesis.
4. **Global assignment**: hypotheses are accepted greedily by (number of
   supporting views, mean cost), re-evaluating after each acceptance the hypotheses
   that share a detection with it, so each detection is used at most once and
   each object gets at most one detection per view.
   Accepted tracks are then re-triangulated from all their views and extended
   into the views they missed by a Hungarian assignment per view
   (``scipy.optimize.linear_sum_assignment``) over the still unused detections.
5. A second round seeds hypotheses from *every* view pair among the leftover
   detections (objects seen in few views).
6. **Verification with the full ellipsoid** (:mod:`fusion.verification`): each
   track's closed-form ellipsoid is fitted and every member tested against its
   exact image; members that do not fit are swapped with another track's,
   replaced or evicted, tracks whose ellipsoids coincide are merged, three-view
   tracks that fit badly lose the member the pairwise tangency test points at,
   and two-view tracks take the epipolar tangency test. What remains is
   reported unassigned.

When a detection carries an ``object_id`` (a known association), it is used
as is: those detections form their tracks directly and take no part in the
geometric association.

Units: metres in 3D, pixels in 2D. Views are indexed 0..V-1 in the order of
the ``cameras`` list.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass, field
from itertools import combinations

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from tqdm import tqdm

from quadric_slam.camera import Camera, triangulate_rays
from quadric_slam.ellipse import dual_conic_to_ellipse
from quadric_slam.ellipsoid import Ellipsoid
from quadric_slam.projection import dual_conic_of_spheres, image_parts, sphere_image_entries

from .seed_score import SEED_MIN_SCORE
from .verification import TrackVerifier, VerificationConfig


MIN_TRACK_VIEWS = 2  # a track: detections of one object in at least two views (what two views fix)
MIN_STRONG_MEMBERS = 2  # an object is founded by at least two detections that are not weak
MIN_VIEWS_ONE_STRONG = 3  # ... or, with weak_partner_seeds, by one in a track of at least this many views
WEAK_REASON = (f"no consistent detection of the same object in another view with at least {MIN_STRONG_MEMBERS} "
               "strong ones (a low-score or high-sigma detection may join an object but never founds one)")


def weak_detections(scores: np.ndarray, sigmas: np.ndarray, ellipses: np.ndarray,
                    config: "AssociationConfig") -> np.ndarray:
    """Weak flags (N,) of one view's detections: score below ``seed_min_score`` or centre sigma above
    ``seed_max_sigma_rel`` x the ellipse's mean radius ``sqrt(a b)``.

    ``scores`` (N,) with NaN for "no score" (never weak by score); ``sigmas`` (N, 5) with NaN rows for
    "no sigma" (never weak by sigma).
    """
    e = np.asarray(ellipses, float).reshape(-1, 5)
    sc = np.asarray(scores, float).reshape(len(e))
    sg = np.asarray(sigmas, float).reshape(len(e), 5)
    center_sigma = np.sqrt(0.5 * (sg[:, 0] ** 2 + sg[:, 1] ** 2))
    with np.errstate(invalid="ignore"):
        low = sc < config.seed_min_score
        vague = center_sigma > config.seed_max_sigma_rel * ellipse_mean_radius(e)
    return low | vague


def _founded(n_strong: int, n_views: int, config: "AssociationConfig") -> bool:
    """Whether a track of ``n_views`` detections, ``n_strong`` of them strong, may be an object."""
    if n_strong >= MIN_STRONG_MEMBERS:
        return True
    return config.weak_partner_seeds and n_strong >= 1 and n_views >= MIN_VIEWS_ONE_STRONG


@dataclass
class AssociationConfig:
    """Gates and weights of the association (dimensionless unless stated).

    A track needs detections in at least ``MIN_TRACK_VIEWS`` (2) views; how many views a *reported* object
    needs is the pipeline's one ``min_views`` setting (``localize --min-views``), applied after the association.
    """

    max_ray_gap: float = 0.5
    """Pair gate: closest distance of the two centre rays over the mean implied radius."""
    max_radius_log_ratio: float = float(np.log(1.8))
    """Pair gate: |log(r_i / r_j)| of the radii implied by the two ellipses (elongated objects vary)."""
    max_match_cost: float = 0.45
    """Verification gate on ``|dc| / s_pred + size_weight * |log(s_obs / s_pred)|``."""
    size_weight: float = 1.0
    """Weight of the size term ``|log(s_obs / s_pred)|`` against the centre term in the match cost."""
    pixel_tolerance: float = 1.0
    """Pixels of centre distance and of mean-radius difference forgiven in the cost (detection noise)."""
    refinement_passes: int = 2
    """Accepted tracks are re-triangulated from all their views and re-verified this many times."""
    duplicate_cell: float = 0.2
    """Seed spheres closer than this fraction of the median radius (same radius bin) are verified once."""
    min_support_fraction: float = 0.4
    """A track must be detected in at least this fraction of the views its sphere projects into
    (centre inside the image); removes ghost tracks made of false positives in a few of many views."""
    candidates_per_view: int = 4
    """How many nearest detections (by centre) per view each hypothesis keeps as candidates."""
    partners_per_detection: int = 3
    """In a pair test each detection keeps its best few partners in the other view (rows and columns)."""
    all_pairs_up_to: int = 8
    """With at most this many views every view pair seeds hypotheses; above, ``partners_per_view``."""
    partners_per_view: int = 4
    """With more than ``all_pairs_up_to`` views, each view seeds with this many partner views (parallax closest
    to ``ideal_parallax_deg``)."""
    min_parallax_deg: float = 2.0
    """View pairs whose triangulation angle at the scene is below this seed no hypotheses."""
    ideal_parallax_deg: float = 40.0
    """The triangulation angle (degrees) at the scene of the partner views a view prefers for seeding."""
    verify: bool = True
    """Run the full-ellipsoid verification (step 6 of the module docstring)."""
    seed_min_score: float = SEED_MIN_SCORE
    """Detections scoring below this are weak: they join objects, never seed them (how the default was chosen:
    :data:`fusion.seed_score.SEED_MIN_SCORE`)."""
    seed_max_sigma_rel: float = 0.25
    """Detections whose centre sigma exceeds this fraction of their mean radius ``sqrt(a b)`` are weak."""
    weak_partner_seeds: bool = True
    """A last round over the detections left unassigned seeds pairs of one strong and one weak detection
    (never two weak ones); an object then needs ``MIN_STRONG_MEMBERS`` strong detections, or one strong one
    in a track of at least ``MIN_VIEWS_ONE_STRONG`` views (three mutually consistent views are evidence that
    a lone false positive cannot give)."""
    verification: VerificationConfig = field(default_factory=VerificationConfig)
    """Gates of the full-ellipsoid verification (:class:`fusion.verification.VerificationConfig`)."""


@dataclass
class Association:
    """The result: tracks (objects) and the detections left unassigned.

    ``tracks[t]`` maps view index -> detection index. ``centers`` (T, 3) and
    ``radii`` (T,) are the sphere estimates of the tracks (metres), useful as a
    coarse initial guess. ``unassigned`` lists ``(view, detection)`` pairs;
    ``unassigned_reason`` gives a short reason for each.
    """

    tracks: list[dict[int, int]] = field(default_factory=list)
    centers: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    radii: np.ndarray = field(default_factory=lambda: np.zeros(0))
    track_ids: list[int | None] = field(default_factory=list)
    unassigned: list[tuple[int, int]] = field(default_factory=list)
    unassigned_reason: list[str] = field(default_factory=list)
    ellipsoids: list[Ellipsoid | None] = field(default_factory=list)
    """Per track, the closed-form ellipsoid the verification fitted (None: known id, two views, or no fit)."""


# ----------------------------------------------------------------------------- geometry helpers


def ellipse_mean_radius(ellipses: np.ndarray) -> np.ndarray:
    """``s = sqrt(a b)`` (pixels), the radius of the circle with the ellipse's area."""
    e = np.asarray(ellipses, float)
    return np.sqrt(e[..., 2] * e[..., 3])


def center_rays(camera: Camera, centers: np.ndarray) -> np.ndarray:
    """Unit world directions ``(N, 3)`` of the viewing rays through pixels ``(N, 2)``."""
    c = np.asarray(centers, float).reshape(-1, 2)
    homog = np.concatenate([c, np.ones((len(c), 1))], axis=1)
    d_cam = np.linalg.solve(camera.K, homog.T).T
    d = d_cam @ camera.camera_to_world[:3, :3].T
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def radius_from_apparent_size(mean_radius_px: np.ndarray, distance: np.ndarray, focal_px: float) -> np.ndarray:
    """Sphere radius (m) whose image has mean radius ``s`` px at ``distance`` m: ``D sin(atan(s / f))``."""
    half_angle = np.arctan(np.asarray(mean_radius_px, float) / focal_px)
    return np.asarray(distance, float) * np.sin(half_angle)


def _focal(camera: Camera) -> float:
    return float(np.sqrt(camera.K[0, 0] * camera.K[1, 1]))


def sphere_images(p: np.ndarray, centers: np.ndarray, radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Image centres and mean radii ``(cx, cy, sqrt(a b))`` (H, 3), pixels, of spheres (centres (H, 3), radii (H,),
    metres) by ``P`` (3, 4); the projection and validity rule of :mod:`quadric_slam.projection`
    (``sqrt(a b) = det(M)^(1/4)``; :func:`~quadric_slam.projection.sphere_image_entries`). Invalid rows (second
    item False) hold NaN."""
    valid, x0, x1, m00, m01, m11 = sphere_image_entries(p, centers, radii)
    out = np.stack([x0, x1, np.sqrt(np.sqrt(m00 * m11 - m01 * m01))], axis=1)
    out[~valid] = np.nan
    return out, valid


def project_spheres(camera: Camera, centers: np.ndarray, radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact image ellipses ``(H, 5)`` of spheres and a validity mask ``(H,)`` (invalid rows hold NaN).

    ``C* = P Q* P^T`` and the validity rule (the sphere lies wholly in front of the camera) of
    :mod:`quadric_slam.projection`.
    """
    img = image_parts(*dual_conic_of_spheres(camera.P, centers, radii))
    out = np.full((len(img.valid), 5), np.nan)
    if np.any(img.valid):
        out[img.valid] = dual_conic_to_ellipse(img.dual_conic[img.valid])
    return out, img.valid


def _triangulate(origins: np.ndarray, directions: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """:func:`quadric_slam.camera.triangulate_rays` with a 1e-12 ridge (pairs of nearly parallel rays stay solvable)."""
    return triangulate_rays(origins, directions, weights, ridge=1e-12)


# ----------------------------------------------------------------------------- the associator


class _Views:
    """Per-view arrays shared by the association steps."""

    def __init__(self, cameras: list[Camera], ellipses: list[np.ndarray], weak: list[np.ndarray] | None = None):
        self.cameras = cameras
        self.ellipses = [np.asarray(e, float).reshape(-1, 5) for e in ellipses]
        self.weak = [np.zeros(len(e), bool) for e in self.ellipses] if weak is None else [
            np.asarray(w, bool).reshape(len(e)) for w, e in zip(weak, self.ellipses)]
        self.sizes = [ellipse_mean_radius(e) for e in self.ellipses]
        self.rays = [center_rays(c, e[:, :2]) for c, e in zip(cameras, self.ellipses)]
        self.origins = np.stack([c.center for c in cameras]) if cameras else np.zeros((0, 3))
        self.P = [c.P for c in cameras]
        self.focals = np.array([_focal(c) for c in cameras])
        self.trees = [cKDTree(e[:, :2]) if len(e) else None for e in self.ellipses]

    def __len__(self) -> int:
        return len(self.cameras)


def choose_view_pairs(cameras: list[Camera], config: AssociationConfig) -> list[tuple[int, int]]:
    """View pairs that seed hypotheses: all pairs for few views, else the best-parallax partners per view.

    The parallax of a pair is the angle at the scene centre (the least-squares
    closest point to all optical axes) between the two camera centres.
    """
    v = len(cameras)
    if v < 2:
        return []
    all_pairs = list(combinations(range(v), 2))
    if v <= config.all_pairs_up_to:
        return all_pairs
    origins = np.stack([c.center for c in cameras])
    axes = np.stack([c.camera_to_world[:3, 2] for c in cameras])
    scene = _triangulate(origins[None], axes[None])[0]
    to_cam = origins - scene
    to_cam /= np.maximum(np.linalg.norm(to_cam, axis=1, keepdims=True), 1e-12)
    parallax = np.degrees(np.arccos(np.clip(to_cam @ to_cam.T, -1.0, 1.0)))
    chosen: set[tuple[int, int]] = set()
    for i in range(v):
        order = np.argsort(np.abs(parallax[i] - config.ideal_parallax_deg))
        picked = [j for j in order if j != i and parallax[i, j] >= config.min_parallax_deg][: config.partners_per_view]
        chosen.update((min(i, j), max(i, j)) for j in picked)
    return sorted(chosen)


def _epipolar_candidates(views: _Views, i: int, j: int, ai: np.ndarray, aj: np.ndarray,
                         config: AssociationConfig) -> tuple[np.ndarray, np.ndarray]:
    """Candidate pairs ``(a in ai, b in aj)`` whose centre rays lie in nearly the same epipolar plane.

    Every plane through the baseline ``o_i -> o_j`` is an epipolar plane; a ray's
    plane is its angle ``psi`` about the baseline. Two rays whose closest distance
    is ``g`` at distance ``rho`` from the baseline differ in ``psi`` by at least
    ``asin(g / rho)``; with the pair gates (``g < max_ray_gap * r_mean``,
    ``r_mean <= (1 + exp(max_radius_log_ratio)) / 2 * r_i``, ``r_i = t sin(alpha)``,
    ``rho = t sin(beta)``: ``alpha`` the ellipse's angular radius, ``beta`` the ray's
    angle to the baseline) the window ``|dpsi| < asin(k sin(alpha) / sin(beta))``
    loses no pair that could pass. Detections of view j are sorted by ``psi``
    and each detection of view i takes the window by binary search, so the cost
    grows with the number of detections near each epipolar line, not N_i x N_j.
    """
    base = views.origins[j] - views.origins[i]
    length = float(np.linalg.norm(base))
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    if length < 1e-9:
        return empty  # same centre: no parallax, nothing can be triangulated
    bhat = base / length
    u = np.cross(bhat, [1.0, 0.0, 0.0] if abs(bhat[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(bhat, u)
    d1, d2 = views.rays[i][ai], views.rays[j][aj]
    psi1 = np.arctan2(d1 @ v, d1 @ u)
    psi2 = np.arctan2(d2 @ v, d2 @ u)
    sin_beta = np.sqrt(np.maximum(1.0 - (d1 @ bhat) ** 2, 0.0))
    sin_alpha = np.sin(np.arctan(views.sizes[i][ai] / views.focals[i]))
    k = config.max_ray_gap * 0.5 * (1.0 + np.exp(config.max_radius_log_ratio)) * 1.05
    ratio = k * sin_alpha / np.maximum(sin_beta, 1e-12)
    window = np.where(ratio < 1.0, np.arcsin(np.minimum(ratio, 1.0)), np.pi)
    order = np.argsort(psi2)
    ext = np.concatenate([psi2[order] - 2 * np.pi, psi2[order], psi2[order] + 2 * np.pi])  # wrap-around at +-pi
    ext_idx = np.concatenate([order, order, order])
    lo = np.searchsorted(ext, psi1 - window, side="left")
    hi = np.searchsorted(ext, psi1 + window, side="right")
    hi = np.minimum(hi, lo + len(aj))  # a full window holds every detection once
    counts = hi - lo
    if counts.sum() == 0:
        return empty
    rows = np.repeat(np.arange(len(ai)), counts)
    starts = np.repeat(lo - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts)
    cols = ext_idx[np.arange(counts.sum()) + starts]
    return ai[rows], aj[cols]


def _rank_within(groups: np.ndarray, score: np.ndarray) -> np.ndarray:
    """Rank (0 = best, lowest score) of each element within its group."""
    order = np.lexsort((score, groups))
    g = groups[order]
    first = np.concatenate([[True], g[1:] != g[:-1]])
    start = np.maximum.accumulate(np.where(first, np.arange(len(g)), 0))
    rank = np.empty(len(g), np.int64)
    rank[order] = np.arange(len(g)) - start
    return rank


def _pair_hypotheses(views: _Views, i: int, j: int, active: list[np.ndarray], config: AssociationConfig,
                     strong: list[np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Sphere hypotheses ``(centres (H, 3), radii (H,))`` from the gated detection pairs of views i and j.

    Vectorised over all candidate pairs at once (see :func:`_epipolar_candidates`). ``strong`` given: only
    pairs of one strong and one weak detection seed (the strong pairs seeded an earlier round).
    """
    ai, aj = np.flatnonzero(active[i]), np.flatnonzero(active[j])
    none = (np.zeros((0, 3)), np.zeros(0))
    if len(ai) == 0 or len(aj) == 0:
        return none
    ia, jb = _epipolar_candidates(views, i, j, ai, aj, config)
    if len(ia) == 0:
        return none
    o1, o2 = views.origins[i], views.origins[j]
    d1, d2 = views.rays[i][ia], views.rays[j][jb]  # (P, 3)
    w0 = o1 - o2
    b = np.einsum("pi,pi->p", d1, d2)
    d, e = d1 @ w0, d2 @ w0
    denom = np.maximum(1.0 - b**2, 1e-12)
    t1 = (b * e - d) / denom  # distance along ray 1
    t2 = (e - b * d) / denom  # distance along ray 2
    p1 = o1 + t1[:, None] * d1
    p2 = o2 + t2[:, None] * d2
    gap = np.linalg.norm(p1 - p2, axis=1)
    r1 = radius_from_apparent_size(views.sizes[i][ia], t1, views.focals[i])
    r2 = radius_from_apparent_size(views.sizes[j][jb], t2, views.focals[j])
    r_mean = 0.5 * (r1 + r2)
    ok = (t1 > r1) & (t2 > r2) & (r1 > 0) & (r2 > 0)
    if strong is not None:
        ok &= strong[i][ia] != strong[j][jb]
    with np.errstate(divide="ignore", invalid="ignore"):
        log_ratio = np.abs(np.log(np.where(ok, r1 / np.where(ok, r2, 1.0), 1.0)))
        ok &= (gap < config.max_ray_gap * r_mean) & (log_ratio < config.max_radius_log_ratio)
        score = np.where(ok, gap / r_mean + log_ratio, np.inf)
    # keep, per detection, only its best few partners (rows and columns): the rest are ghosts along
    # the epipolar line that would only cost verification time
    kp = config.partners_per_detection
    ok &= (_rank_within(ia, score) < kp) | (_rank_within(jb, score) < kp)
    sel = np.flatnonzero(ok)
    if len(sel) == 0:
        return none
    c, r = _correct_pair(views, i, j, ia[sel], jb[sel], 0.5 * (p1[sel] + p2[sel]), np.sqrt(r1[sel] * r2[sel]))
    keep = np.isfinite(r) & (r > 0) & np.all(np.isfinite(c), axis=1)
    return c[keep], r[keep]


def _correct_pair(views: _Views, i: int, j: int, det_i: np.ndarray, det_j: np.ndarray,
                  centers: np.ndarray, radii: np.ndarray, iterations: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Refine pair spheres: shift the observed centres by the sphere's perspective offset, re-triangulate, rescale."""
    obs = [views.ellipses[i][det_i], views.ellipses[j][det_j]]
    cams = [views.cameras[i], views.cameras[j]]
    projections = [views.P[i], views.P[j]]
    origins = np.stack([views.origins[i], views.origins[j]])
    for _ in range(iterations):
        dirs, scale_logs, valid_all = [], [], np.ones(len(centers), bool)
        for cam, p, e in zip(cams, projections, obs):
            pred, valid = sphere_images(p, centers, radii)
            valid_all &= valid
            offset = np.where(valid[:, None], pred[:, :2] - cam.project(centers), 0.0)
            dirs.append(center_rays(cam, e[:, :2] - offset))
            with np.errstate(divide="ignore", invalid="ignore"):
                scale_logs.append(np.where(valid,
                                           np.log(ellipse_mean_radius(e) / np.where(valid, pred[:, 2], 1.0)), 0.0))
        d = np.stack(dirs, axis=1)  # (H, 2, 3)
        new_c = _triangulate(np.broadcast_to(origins, d.shape), d)
        new_r = radii * np.exp(0.5 * (scale_logs[0] + scale_logs[1]))
        centers = np.where(valid_all[:, None], new_c, centers)
        radii = np.where(valid_all, new_r, radii)
    return centers, radii


def match_cost(dc_px: np.ndarray, s_obs: np.ndarray, s_pred: np.ndarray, config: AssociationConfig) -> np.ndarray:
    """``max(dc - tol, 0) / s_pred + w * max(|log(s_obs / s_pred)| - tol / s_pred, 0)`` (dimensionless)."""
    tol = config.pixel_tolerance
    with np.errstate(divide="ignore", invalid="ignore"):
        center = np.maximum(dc_px - tol, 0.0) / s_pred
        size = np.maximum(np.abs(np.log(s_obs / s_pred)) - tol / s_pred, 0.0)
    return center + config.size_weight * size


@dataclass
class _Hypotheses:
    """Candidate matches of H sphere hypotheses in V views: detection ids ``(H, V, K)`` (-1 none) and costs."""

    det: np.ndarray
    cost: np.ndarray


def _verify(views: _Views, centers: np.ndarray, radii: np.ndarray, active: list[np.ndarray],
            config: AssociationConfig) -> _Hypotheses:
    """Project every hypothesis into every view and keep the K nearest active detections with their costs.

    A detection farther than ``max_match_cost * s_pred + pixel_tolerance`` from the predicted centre costs more
    than the gate, so each hypothesis needs the tree searched only that far: the hypotheses are queried in groups
    of similar ``s_pred`` (one octave each), each with its group's largest radius (the same candidates as one
    query with the largest radius of all, at a fraction of the cost: a few hypotheses near a camera have huge
    images). Only rows with two or more candidates under the gate are sorted by cost.
    """
    h, v, k = len(centers), len(views), config.candidates_per_view
    det = np.full((h, v, k), -1, dtype=np.int32)
    cost = np.full((h, v, k), np.inf)
    for view in range(v):
        tree = views.trees[view]
        if tree is None or h == 0:
            continue
        pred, valid = sphere_images(views.P[view], centers, radii)
        cam = views.cameras[view]
        inside = valid & (pred[:, 0] > -0.5 * cam.width) & (pred[:, 0] < 1.5 * cam.width)
        inside &= (pred[:, 1] > -0.5 * cam.height) & (pred[:, 1] < 1.5 * cam.height)
        rows = np.flatnonzero(inside)
        if len(rows) == 0:
            continue
        n = tree.n
        kk = min(k + 4, n)  # a few extra: inactive detections are filtered out below
        s_pred = pred[rows, 2]
        dist, idx = _bounded_query(tree, pred[rows, :2], s_pred, kk, config)
        found = idx < n
        f_row, f_col = np.nonzero(found)
        f_det = idx[f_row, f_col]
        ok = active[view][f_det]
        f_row, f_col, f_det = f_row[ok], f_col[ok], f_det[ok]
        f_cost = match_cost(dist[f_row, f_col], views.sizes[view][f_det], s_pred[f_row], config)
        gate = f_cost < config.max_match_cost
        f_row, f_col, f_det, f_cost = f_row[gate], f_col[gate], f_det[gate], f_cost[gate]
        if len(f_row) == 0:
            continue
        n_ok = np.bincount(f_row, minlength=len(rows))
        one = n_ok[f_row] == 1  # a single candidate under the gate: it comes first, no sort needed
        det[rows[f_row[one]], view, 0] = f_det[one]
        cost[rows[f_row[one]], view, 0] = f_cost[one]
        many = np.flatnonzero(n_ok >= 2)
        if len(many) == 0:
            continue
        c = np.full((len(rows), kk), np.inf)
        c[f_row, f_col] = f_cost
        c = c[many]
        order = np.argsort(c, axis=1)[:, :k]
        c_sorted = np.take_along_axis(c, order, axis=1)
        i_sorted = np.where(np.isfinite(c_sorted), np.take_along_axis(idx[many], order, axis=1), -1)
        kw = c_sorted.shape[1]
        det[rows[many], view, :kw] = i_sorted
        cost[rows[many], view, :kw] = c_sorted
    return _Hypotheses(det, cost)


def _bounded_query(tree: cKDTree, points: np.ndarray, s_pred: np.ndarray, kk: int,
                   config: AssociationConfig) -> tuple[np.ndarray, np.ndarray]:
    """``tree.query(points, kk)`` (distances (M, kk), indices (M, kk); ``tree.n`` where none) searched per point only
    as far as a detection could pass the match gate (``max_match_cost * s_pred + pixel_tolerance``, with margin):
    the points are grouped by octave of ``s_pred`` and each group takes its largest bound."""
    m = len(points)
    dist = np.empty((m, kk))
    idx = np.empty((m, kk), np.int64)
    octave = np.floor(np.log2(s_pred)).astype(np.int64)
    order = np.argsort(octave, kind="stable")
    cuts = np.flatnonzero(np.diff(octave[order])) + 1
    for group in np.split(order, cuts):
        bound = float(np.max(s_pred[group]) * config.max_match_cost * 1.01 + config.pixel_tolerance + 1e-9)
        # workers=-1: the queries of a large group run on every core (the only threaded step of the association)
        d, i = tree.query(points[group], k=kk, distance_upper_bound=bound, workers=-1 if len(group) > 2048 else 1)
        dist[group], idx[group] = d.reshape(len(group), kk), i.reshape(len(group), kk)
    return dist, idx


def _flat_used(used: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """All views' ``used`` flags in one array, and each view's offset into it."""
    offsets = np.concatenate([[0], np.cumsum([len(u) for u in used])]).astype(np.int64)
    return np.concatenate(used + [np.zeros(1, bool)]), offsets


def _available(gdet: np.ndarray, cost: np.ndarray, used_flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per hypothesis and view, the first still unused candidate: ``(slot (..., V), cost (..., V))``; slot -1 none.

    ``gdet`` (..., V, K) indexes ``used_flat`` (-1: no candidate, which reads ``used_flat``'s last entry, always
    False; its cost is inf). Vectorised over the K candidate columns (K is small: a reduction over such a
    short axis costs more per row than a few whole-array passes).
    """
    ok = ~used_flat[gdet] & np.isfinite(cost)
    k = cost.shape[-1]
    slot = np.full(cost.shape[:-1], -1, np.int64)
    best = np.full(cost.shape[:-1], np.inf)
    for j in range(k - 1, -1, -1):  # the first usable column wins
        slot = np.where(ok[..., j], j, slot)
        best = np.where(ok[..., j], cost[..., j], best)
    return slot, best


def _priorities(ccost: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Support (number of views with a candidate) and mean cost of hypotheses' current candidates ``(..., V)``."""
    finite = np.isfinite(ccost)
    n = finite.sum(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return n, np.where(finite, ccost, 0.0).sum(axis=-1) / n


class _CandidatesOfDetection:
    """Inverted index: where (flat positions into ``gdet``, shape (H, V, K)) each flat detection id is a candidate."""

    def __init__(self, gdet: np.ndarray):
        ids = gdet.reshape(-1)
        pos = np.flatnonzero(ids >= 0)
        key = ids[pos]
        # any order within one id will do; 16-bit keys take numpy's radix sort (several times faster)
        order = np.argsort(key.astype(np.int16), kind="stable") if len(key) and key.max() < 2**15 else np.argsort(key)
        self.pos = pos[order]
        self.ids = ids[self.pos]

    def of(self, detection_ids: list[int]) -> np.ndarray:
        """The positions listing any of ``detection_ids``."""
        wanted = np.asarray(detection_ids, self.ids.dtype)  # the index's own dtype: no cast of the whole index
        lo = np.searchsorted(self.ids, wanted, side="left")
        hi = np.searchsorted(self.ids, wanted, side="right")
        return np.concatenate([self.pos[a:b] for a, b in zip(lo.tolist(), hi.tolist())])


def _distinct_candidates(hyp: _Hypotheses, gdet: np.ndarray, used_flat: np.ndarray,
                         min_views: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The hypotheses worth selecting from, in increasing index: support >= ``min_views``, and of those with the
    same initial assignment (the same object seen from several seed pairs) only the cheapest. Returns them and
    their current ``(slot, cost)`` (:func:`_available`)."""
    slot, ccost = _available(gdet, hyp.cost, used_flat)
    support, mean_cost = _priorities(ccost)
    keep = np.flatnonzero(support >= min_views)
    if len(keep) == 0:
        return keep, slot[keep], ccost[keep]
    best = np.where(slot[keep] >= 0,
                    np.take_along_axis(hyp.det[keep], np.maximum(slot[keep], 0)[..., None], -1)[..., 0], -1)
    order = np.lexsort((mean_cost[keep], -support[keep]))
    live = np.sort(keep[order][_first_of_equal_rows(best[order])])
    return live, slot[live], ccost[live]


_ROW_HASH_WEIGHTS = np.random.default_rng(0).integers(0, 2**63, 64, dtype=np.uint64) * np.uint64(2) + np.uint64(1)


def _first_of_equal_rows(rows: np.ndarray) -> np.ndarray:
    """Positions of the first occurrence of each distinct row of ``rows`` (N, V) ints >= -1, in no particular order:
    ``np.unique(rows, axis=0, return_index=True)[1]``'s set, found by a hash of each row (a wrapping ``uint64``
    weighted sum, random odd weights) and a stable sort, which is checked: rows with the same hash must be equal,
    else ``np.unique``."""
    weights = _ROW_HASH_WEIGHTS[: rows.shape[1]] if rows.shape[1] <= len(_ROW_HASH_WEIGHTS) else np.random.default_rng(
        0).integers(0, 2**63, rows.shape[1], dtype=np.uint64) * np.uint64(2) + np.uint64(1)
    key = ((rows + 1).astype(np.uint64) * weights).sum(axis=1, dtype=np.uint64)
    srt = np.argsort(key, kind="stable")
    ks = key[srt]
    new = np.concatenate([[True], ks[1:] != ks[:-1]])
    same = ~new[1:]
    if np.any(rows[srt[1:][same]] != rows[srt[:-1][same]]):  # a hash collision: the exact (slower) way
        return np.unique(rows, axis=0, return_index=True)[1]
    return srt[new]


def _greedy_accept(hyp: _Hypotheses, used: list[np.ndarray], min_views: int) -> list[dict[int, int]]:
    """Greedy selection by (support, mean cost); marks the detections it takes in ``used``.

    The best hypothesis (most views with an unused candidate, then the lowest mean cost of its cheapest unused
    candidates, then the lowest index) is accepted and its detections are marked used; every hypothesis whose
    current candidate in a view was one of them then moves on to its next unused candidate there and has its
    priority recomputed (an inverted index from detections to the (hypothesis, view, slot) places listing them),
    so the priorities are always current. Priorities only worsen as detections get used, so
    the candidates of the current best support are kept as a set and only re-found when it empties.
    """
    h, v = hyp.det.shape[:2]
    if h == 0:
        return []
    used_flat, offsets = _flat_used(used)
    gdet = np.where(hyp.det >= 0, hyp.det + offsets[:v].astype(np.int32)[None, :, None], np.int32(-1))
    live, slot, ccost = _distinct_candidates(hyp, gdet, used_flat, min_views)
    if len(live) == 0:
        return []
    det, g, cost = hyp.det[live], gdet[live], hyp.cost[live]
    support, mean_cost = _priorities(ccost)
    index = _CandidatesOfDetection(g)
    k_cand = g.shape[2]
    slot_flat, ccost_flat = slot.reshape(-1), ccost.reshape(-1)
    g_pairs, cost_pairs = g.reshape(-1, k_cand), cost.reshape(-1, k_cand)
    accepted = np.zeros(len(live), bool)
    tracks = []
    top, tied = 0, np.zeros(0, np.int64)
    while True:
        # the hypotheses with the most support (``tied``, in increasing index); supports only fall, so no
        # other hypothesis joins them and the set is only re-found when it empties
        tied = tied[support[tied] == top]
        if len(tied) == 0:
            top = int(support.max())
            if top < min_views:
                break
            tied = np.flatnonzero(support == top)
        k = int(tied[np.argmin(mean_cost[tied])])
        track = {view: int(det[k, view, s]) for view, s in enumerate(slot[k].tolist()) if s >= 0}
        taken = [int(offsets[view]) + d for view, d in track.items()]
        used_flat[taken] = True
        tracks.append(track)
        accepted[k] = True
        support[k] = -1  # each hypothesis gives at most one track
        # only a (hypothesis, view) whose current candidate was just taken changes: it moves on to its next
        # unused one (the earlier ones were used already); the others keep their candidate and priority
        pair, col = np.divmod(index.of(taken), k_cand)
        pair = pair[slot_flat[pair] == col]
        pair = pair[~accepted[pair // v]]
        if len(pair) == 0:
            continue
        slot_flat[pair], ccost_flat[pair] = _available(g_pairs[pair], cost_pairs[pair], used_flat)
        hit = np.unique(pair // v)
        support[hit], mean_cost[hit] = _priorities(ccost[hit])
    for view in range(len(used)):
        used[view][:] = used_flat[offsets[view]:offsets[view + 1]]
    return tracks


def _track_spheres(views: _Views, tracks: list[dict[int, int]], iterations: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Sphere (centre, radius) of each track from all its views (perspective-corrected triangulation)."""
    t, v = len(tracks), len(views)
    if t == 0:
        return np.zeros((0, 3)), np.zeros(0)
    w = np.zeros((t, v))
    centers_px = np.zeros((t, v, 2))
    sizes = np.ones((t, v))
    for ti, track in enumerate(tracks):
        for view, d in track.items():
            w[ti, view] = 1.0
            centers_px[ti, view] = views.ellipses[view][d, :2]
            sizes[ti, view] = views.sizes[view][d]
    origins = np.broadcast_to(views.origins, (t, v, 3))
    offsets = np.zeros((t, v, 2))
    radii = None
    centers = None
    for _ in range(iterations + 1):
        dirs = np.stack([center_rays(views.cameras[view], centers_px[:, view] - offsets[:, view])
                         for view in range(v)], axis=1)
        centers = _triangulate(origins, dirs, w)
        dist = np.linalg.norm(centers[:, None, :] - views.origins[None], axis=-1)
        if radii is None:
            r_each = radius_from_apparent_size(sizes, dist, views.focals[None, :])
            radii = np.exp((w * np.log(np.maximum(r_each, 1e-12))).sum(1) / w.sum(1))
        logs = np.zeros((t, v))
        for view in range(v):
            pred, valid = sphere_images(views.P[view], centers, radii)
            ok = valid & (w[:, view] > 0)
            offsets[ok, view] = pred[ok, :2] - views.cameras[view].project(centers[ok])
            logs[ok, view] = np.log(sizes[ok, view] / pred[ok, 2])
        radii = radii * np.exp((w * logs).sum(1) / w.sum(1))
    return centers, radii


def reassign_per_view(views: _Views, tracks: list[dict[int, int]], free: list[np.ndarray],
                      config: AssociationConfig) -> list[dict[int, int]]:
    """Re-match every track in every view by a Hungarian assignment (``linear_sum_assignment``).

    Each track's sphere is triangulated from all its current detections; in each
    view the tracks are assigned to the detections marked in ``free`` by the
    match cost (gated at ``max_match_cost``), so a detection goes to the track it
    fits best rather than to the one accepted first. Tracks left with fewer than
    ``MIN_TRACK_VIEWS`` views are dropped.
    """
    if not tracks:
        return []
    centers, radii = _track_spheres(views, tracks)
    new_tracks: list[dict[int, int]] = [{} for _ in tracks]
    n_visible = np.zeros(len(tracks), np.int64)
    for view in range(len(views)):
        cam = views.cameras[view]
        pred, valid = sphere_images(views.P[view], centers, radii)
        with np.errstate(invalid="ignore"):
            n_visible += (valid & (pred[:, 0] >= 0) & (pred[:, 0] <= cam.width - 1)
                          & (pred[:, 1] >= 0) & (pred[:, 1] <= cam.height - 1))
        cand = np.flatnonzero(free[view])
        if len(cand) == 0:
            continue
        rows = np.flatnonzero(valid)
        if len(rows) == 0:
            continue
        # sparse candidate edges (track, free detection) from a k-d tree over the free detections
        s_pred = pred[rows, 2]
        tree = cKDTree(views.ellipses[view][cand, :2])
        k = min(config.candidates_per_view + 4, len(cand))
        bound = float(np.max(s_pred) * config.max_match_cost * 1.01 + config.pixel_tolerance + 1e-9)
        dist, idx = tree.query(pred[rows, :2], k=k, distance_upper_bound=bound)
        dist, idx = dist.reshape(len(rows), k), idx.reshape(len(rows), k)
        found = idx < len(cand)
        idx_safe = np.where(found, idx, 0)
        cost = match_cost(dist, views.sizes[view][cand][idx_safe], s_pred[:, None], config)
        gated = found & np.isfinite(cost) & (cost < config.max_match_cost)
        e_row, e_slot = np.nonzero(gated)
        if len(e_row) == 0:
            continue
        e_col, e_cost = idx_safe[e_row, e_slot], cost[e_row, e_slot]
        # one Hungarian assignment per connected component of the gated bipartite graph (small, independent)
        n_r, n_c = len(rows), len(cand)
        graph = coo_matrix((np.ones(len(e_row)), (e_row, n_r + e_col)), shape=(n_r + n_c, n_r + n_c))
        _, comp = connected_components(graph, directed=False)
        edge_comp = comp[e_row]
        alone = np.bincount(edge_comp)[edge_comp] == 1  # a component of one edge: its assignment is that edge
        for r, c in zip(rows[e_row[alone]].tolist(), cand[e_col[alone]].tolist()):
            new_tracks[r][view] = c
        shared = np.flatnonzero(~alone)
        order = shared[np.argsort(edge_comp[shared], kind="stable")]
        bounds = np.flatnonzero(np.diff(edge_comp[order])) + 1
        for group in np.split(order, bounds) if len(order) else []:
            for r, c in _assign_component(e_row[group].tolist(), e_col[group].tolist(), e_cost[group],
                                          config.max_match_cost):
                new_tracks[int(rows[r])][view] = int(cand[c])
    return [t for t, nv in zip(new_tracks, n_visible)
            if len(t) >= MIN_TRACK_VIEWS and len(t) >= config.min_support_fraction * nv]


def _assign_component(e_row: list[int], e_col: list[int], e_cost: np.ndarray, gate: float) -> list[tuple[int, int]]:
    """Hungarian assignment (``linear_sum_assignment``) of one connected component of gated edges.

    ``e_row``/``e_col`` (track, detection) and ``e_cost`` list the edges; missing pairs cost 1e6. Returns the
    assigned ``(row, column)`` pairs with cost under ``gate``, in the rows' increasing order.
    """
    r_u, c_u = sorted(set(e_row)), sorted(set(e_col))
    r_at, c_at = {r: i for i, r in enumerate(r_u)}, {c: i for i, c in enumerate(c_u)}
    sub = np.full((len(r_u), len(c_u)), 1e6)
    sub[[r_at[r] for r in e_row], [c_at[c] for c in e_col]] = e_cost
    rr, cc = linear_sum_assignment(sub)
    return [(r_u[r], c_u[c]) for r, c in zip(rr.tolist(), cc.tolist()) if sub[r, c] < gate]


def _merge_duplicate_spheres(centers: np.ndarray, radii: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Keep one sphere per grid cell of side ``cell`` x the median radius (and radius bin of ~10 %).

    An object seen in many views is seeded by many view pairs with nearly the same
    sphere; verifying every copy would only repeat work.
    """
    if len(centers) < 2 or cell <= 0:
        return centers, radii
    side = cell * float(np.median(radii))
    keys = np.concatenate([np.floor(centers / side), np.floor(np.log(radii) / 0.1)[:, None]], axis=1).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    first = np.sort(first)
    return centers[first], radii[first]


def _geometric_round(views: _Views, pairs: list[tuple[int, int]], used: list[np.ndarray], config: AssociationConfig,
                     progress: bool = False, weak_partners: bool = False) -> list[dict[int, int]]:
    active = [~u for u in used]
    # weak detections join hypotheses but never seed one alone: pairs of strong ones seed, and with
    # ``weak_partners`` pairs of one strong and one weak detection
    strong = [a & ~w for a, w in zip(active, views.weak)]
    seeding, need_strong = (active, strong) if weak_partners else (strong, None)
    cs, rs = [], []
    for i, j in tqdm(pairs, desc="associating", unit="view pair", file=sys.stderr, disable=not progress):
        c, r = _pair_hypotheses(views, i, j, seeding, config, need_strong)
        cs.append(c)
        rs.append(r)
    if not cs:
        return []
    centers, radii = _merge_duplicate_spheres(np.concatenate(cs), np.concatenate(rs), config.duplicate_cell)
    hyp = _verify(views, centers, radii, active, config)
    trial = [u.copy() for u in used]
    tracks = _greedy_accept(hyp, trial, MIN_TRACK_VIEWS)
    for _ in range(config.refinement_passes):
        # re-triangulate the accepted tracks from all their views (far more accurate than a pair) and
        # select again from scratch: refined spheres first, so fragments of one object merge
        t_c, t_r = _track_spheres(views, tracks)
        ref = _verify(views, t_c, t_r, active, config)
        trial = [u.copy() for u in used]
        tracks = _greedy_accept(ref, trial, MIN_TRACK_VIEWS)
        tracks += _greedy_accept(hyp, trial, MIN_TRACK_VIEWS)
    for view, u in enumerate(trial):
        used[view] |= u
    return tracks


def _leftover(free: list[np.ndarray], tracks: list[dict[int, int]]) -> list[np.ndarray]:
    """Per view, the detections open to association (``free``) that none of ``tracks`` holds."""
    left = [f.copy() for f in free]
    for tr in tracks:
        for view, d in tr.items():
            left[view][d] = False
    return left


def associate(
    cameras: list[Camera],
    ellipses: list[np.ndarray],
    object_ids: list[np.ndarray] | None = None,
    config: AssociationConfig | None = None,
    progress: bool = False,
    weak: list[np.ndarray] | None = None,
) -> Association:
    """Group detections of posed views into objects.

    ``cameras[v]`` and ``ellipses[v]`` (N_v, 5) describe view v. ``object_ids[v]``
    (N_v,) int, with -1 for "unknown", gives known associations, used as is (the
    caller checks that an id appears at most once per view). ``weak[v]`` (N_v,) bool
    marks weak detections (low score or high sigma, see :func:`weak_detections`):
    they may join an object but never seed one, and an object needs at least
    ``MIN_STRONG_MEMBERS`` detections that are not weak. Returns an
    :class:`Association`; tracks with known ids come first, in increasing id.
    """
    config = config or AssociationConfig()
    if len(cameras) != len(ellipses):
        raise ValueError("one ellipse array per camera is required")
    views = _Views(cameras, ellipses, weak)
    used = [np.zeros(len(e), bool) for e in views.ellipses]
    known: dict[int, dict[int, int]] = {}
    if object_ids is not None:
        for view, ids in enumerate(object_ids):
            for d, oid in enumerate(np.asarray(ids, np.int64).reshape(-1)):
                if oid >= 0:
                    known.setdefault(int(oid), {})[view] = d
                    used[view][d] = True
    known_ids = sorted(known)
    tracks_known = [known[k] for k in known_ids]

    geo: list[dict[int, int]] = []
    free = [~u for u in used]  # detections open to geometric association
    if any(f.any() for f in free):
        geo = _geometric_round(views, choose_view_pairs(cameras, config), used, config, progress)
        for _ in range(2):
            geo = reassign_per_view(views, geo, free, config)
        if len(views) > config.all_pairs_up_to:  # second round: every view pair, leftover detections only
            left = _leftover(free, geo)
            geo += _geometric_round(views, list(combinations(range(len(views)), 2)), [~x for x in left], config)
            geo = reassign_per_view(views, geo, free, config)
        left = _leftover(free, geo)
        if config.weak_partner_seeds and any((x & w).any() for x, w in zip(left, views.weak)):
            # last round, leftover detections only: a strong one may seed with a weak one
            geo += _geometric_round(views, choose_view_pairs(cameras, config), [~x for x in left], config,
                                    weak_partners=True)
            geo = reassign_per_view(views, geo, free, config)
    geo_ellipsoids: list[Ellipsoid | None] = [None] * len(geo)
    if geo and config.verify:
        geo, geo_ellipsoids = TrackVerifier(cameras, views.ellipses, config.verification).verify(geo, free)
    strong = [_founded(sum(not views.weak[v][d] for v, d in tr.items()), len(tr), config) for tr in geo]
    weak_only = [tr for tr, ok in zip(geo, strong) if not ok]
    geo = [tr for tr, ok in zip(geo, strong) if ok]
    geo_ellipsoids = [e for e, ok in zip(geo_ellipsoids, strong) if ok]

    tracks = tracks_known + geo
    ids: list[int | None] = [*known_ids, *([None] * len(geo))]
    small = [ti for ti, tr in enumerate(tracks) if len(tr) < MIN_TRACK_VIEWS]
    result = Association()
    reasons: dict[tuple[int, int], str] = {}
    for ti in small:  # known-id objects seen in too few views
        for view, d in tracks[ti].items():
            reasons[(view, d)] = (f"object_id {ids[ti]} is seen in {len(tracks[ti])} view(s), "
                                  f"fewer than {MIN_TRACK_VIEWS}")
    for tr in weak_only:
        for view, d in tr.items():
            reasons[(view, d)] = WEAK_REASON
    keep = [ti for ti in range(len(tracks)) if ti not in set(small)]
    all_ellipsoids = [None] * len(tracks_known) + list(geo_ellipsoids)
    result.tracks = [tracks[ti] for ti in keep]
    result.track_ids = [ids[ti] for ti in keep]
    result.ellipsoids = [all_ellipsoids[ti] for ti in keep]
    result.centers, result.radii = _track_spheres(views, result.tracks)
    in_track = [np.zeros(len(e), bool) for e in views.ellipses]
    for tr in result.tracks:
        for view, d in tr.items():
            in_track[view][d] = True
    for view, mask in enumerate(in_track):
        for d in np.flatnonzero(~mask):
            result.unassigned.append((view, int(d)))
            default = (WEAK_REASON if views.weak[view][d]
                       else "no consistent detection of the same object in another view")
            result.unassigned_reason.append(reasons.get((view, int(d)), default))
    return result
