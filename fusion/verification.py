"""Track verification with the full ellipsoid: the second step of the association.

The sphere hypotheses of :mod:`fusion.association` group detections fast but only test centres and
sizes; two touching objects lined up along an epipolar direction can pass them swapped. Here each
track is tested against the ellipsoid its own detections fix:

1. **Fit** (tracks with >= 3 views): the closed-form dual-quadric solve
   (:func:`fusion.initialization.initialize_ellipsoid`) from all the track's ellipses.
2. **Member misfit**: the fitted ellipsoid is projected exactly (``C* = P Q* P^T``,
   :mod:`quadric_slam.projection`) into each member's
   view and compared with the detection in the factor's residual space
   (:mod:`quadric_slam.quadric_factor`): ``r = (ctr - ctr_det, S - S_det)`` with ``S = M^(1/2)`` the
   square-root shape matrix, ``|r|`` in pixels (Frobenius on ``S``). The misfit is
   ``m = |r| / (tol_px + rel * s_det)`` (``s = sqrt(a b)``, pixels); ``m <= 1`` fits. Exact ellipses of
   one ellipsoid give ``m = 0`` (to rounding); the gates only matter for noisy detections.
3. **Repair** (local search, each move kept only when it lowers the track cost, below): for a track
   whose worst member does not fit, swap its detection in one view with the detection another track
   holds there (the swapped pair of two touching objects), or replace it by an unassigned detection,
   or evict it (tracks with more than 3 views; the detection becomes unassigned and may be taken by
   another track later).
4. **Merge**: two tracks in disjoint views whose ellipsoids coincide (centres closer than
   ``merge_center_fraction`` of the mean radius) become one track when the merged fit fits.
5. **Three-view pruning**: three views fix an ellipsoid with little to spare, so a foreign member drags the
   closed form and its misfit spreads over the right members too; the worst misfit says that a track is
   wrong but not which member is. A three-view track whose worst misfit exceeds ``prune_misfit`` is tested
   pair by pair with the two-view test below: the member whose absence leaves the most consistent pair is
   dropped, when that pair passes at ``prune_pair_pass`` of its gate (the detection becomes unassigned).
6. **Two-view tracks**: the epipolar tangency test of exact conics. Every plane through the two
   camera centres is an epipolar plane; the two planes tangent to the object are tangent to both
   viewing cones, so the two epipolar lines tangent to ellipse ``i`` and those tangent to ellipse ``j``
   belong to the same two planes. With the pencil ``pi(psi) = cos(psi) pi_a + sin(psi) pi_b`` and
   ``l_k(pi) = (P_k P_k^T)^-1 P_k pi`` (the image line of a plane through camera ``k``), the tangent
   planes are the roots of ``l_k^T C*_k l_k = 0``, a binary quadratic form in ``(cos psi, sin psi)``.
   The discrepancy of the two views' root pairs, relative to their angular width, must be under the
   gate (0 for exact ellipses). A failing two-view track is dissolved.

Track cost (for accepting moves): ``sum over members of min(m^2, 1)`` plus 1 per detection a move
leaves unassigned, so a correct reassignment (all members fitting) always wins over an eviction.

Units: metres in 3D, pixels in 2D, radians.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from quadric_slam.camera import Camera
from quadric_slam.ellipsoid import Ellipsoid
from quadric_slam.errors import GeometryError
from quadric_slam.projection import project_dual_quadrics, sqrt_shape
from quadric_slam.quadric_factor import sqrt_shape_matrix

from .initialization import CameraStack, initialize_ellipsoid, initialize_ellipsoids_common


@dataclass
class VerificationConfig:
    """Gates of the ellipsoid verification (pixels where stated, else dimensionless)."""

    tol_px: float = 2.5
    """Pixels of residual forgiven in the misfit (detection noise and the closed form's own error)."""
    rel: float = 0.35
    """Residual forgiven per pixel of the detection's mean radius ``sqrt(a b)``."""
    max_moves_per_track: int = 3
    repair_above: float = 0.02
    """Tracks whose worst misfit exceeds this are searched for a better assignment (moves are kept
    only when they lower the cost, so a low trigger costs time, never accuracy on exact data)."""
    few_views: int = 4
    outlier_ratio: float = 2.5
    """Tracks with more than ``few_views`` views are searched only when a member's misfit exceeds 1 or
    ``outlier_ratio`` x the median misfit of the track (a foreign member stands out among many views;
    among few views it may not, so those are always searched)."""
    ambiguity_rel: float = 1.0
    """Swap / replacement candidates: detections within ``tol_px + ambiguity_rel * s`` px of the member."""
    neighbours: int = 4
    """Per view, at most this many candidates (nearest first) are tried."""
    screen_misfit: float = 2.0
    """Only candidates with at most this misfit under the track's current ellipsoid are refitted."""
    merge_center_fraction: float = 0.35
    tangency_tol_px: float = 4.0
    """Two-view test: pixels of tangent-line offset forgiven. 4 px (with ``tangency_rel`` 0.2) was chosen on the
    validation scenes (data/val3d_{128,512}, shipped detector): 2 px / 0.1 rejected a tenth of the true two-view
    fruit of real detections (recall 71 % against 77 %); 6 px / 0.3 let more false pairs through (precision 0.887)."""
    tangency_rel: float = 0.2
    """Two-view test: discrepancy forgiven regardless of size (the gate is
    ``tangency_rel + tangency_tol_px / (2 s)``)."""
    prune_misfit: float = 0.4
    """Three-view pruning (step 5 of the module docstring): a three-view track whose worst misfit exceeds this is
    tested pair by pair (inf: never). On the validation scenes (data/{val3d,fit3d}_b512, shipped detector) the worst
    misfit of three-view tracks whose detections are all of their object is 0.33 at the 90th percentile, that of
    tracks holding another object's detection 0.36 at the 10th."""
    prune_pair_pass: float = 0.5
    """Three-view pruning: the pair left without the pruned member must pass the two-view test at this fraction of
    its gate (``tangency_rel + tangency_tol_px / (2 s)``)."""


# ----------------------------------------------------------------------------- geometry


def member_residuals(projections: np.ndarray, ellipses: np.ndarray, ellipsoid: Ellipsoid) -> np.ndarray:
    """``|r|`` (N,) in pixels of each detection ``ellipses[k]`` against the ellipsoid's image by ``projections[k]``
    (N, 3, 4); inf where the ellipsoid has no image (the validity rule of :mod:`quadric_slam.projection`)."""
    image = project_dual_quadrics(projections, ellipsoid.dual_quadric())
    d_c = image.center - ellipses[:, :2]
    d_s = sqrt_shape(image.shape) - sqrt_shape_matrix(np.asarray(ellipses, float))
    r = np.sqrt(np.sum(d_c * d_c, axis=1) + np.sum(d_s * d_s, axis=(1, 2)))
    return np.where(image.valid, r, np.inf)


def misfits(residual_px: np.ndarray, ellipses: np.ndarray, config: VerificationConfig) -> np.ndarray:
    """``m = |r| / (tol_px + rel * sqrt(a b))``: the normalised misfit (<= 1 fits)."""
    e = np.asarray(ellipses, float)
    return residual_px / (config.tol_px + config.rel * np.sqrt(e[:, 2] * e[:, 3]))


def _pencil_form(camera: Camera, dual_conic: np.ndarray, pi_a: np.ndarray, pi_b: np.ndarray) -> np.ndarray:
    """The 2x2 form ``B`` with ``[cos, sin] B [cos, sin]^T = l^T C* l`` for the pencil of planes ``pi(psi)``."""
    p = camera.P
    a = np.linalg.solve(p @ p.T, p)  # (P P^T)^-1 P: the image line of a plane through the camera centre
    lines = np.stack([a @ pi_a, a @ pi_b])  # (2, 3)
    return lines @ dual_conic @ lines.T


def _form_roots(b: np.ndarray) -> np.ndarray | None:
    """The two angles ``psi`` (mod pi) with ``[c, s] B [c, s]^T = 0``, or None without two real roots."""
    b00, b01, b11 = b[0, 0], b[0, 1], b[1, 1]
    disc = b01 * b01 - b00 * b11
    if not disc > 0:
        return None
    # roots in t = tan(psi): b11 t^2 + 2 b01 t + b00 = 0, written as angles to avoid division by b11
    r = np.sqrt(disc)
    return np.arctan2(np.array([-b01 + r, -b01 - r]), np.array([b11, b11])) if abs(b11) > 1e-300 else np.array(
        [np.pi / 2, np.arctan2(-b00, 2 * b01)])


def _angle_mod_pi(x: np.ndarray) -> np.ndarray:
    return (np.asarray(x) + np.pi / 2) % np.pi - np.pi / 2


def epipolar_tangency_discrepancy(cam_i: Camera, cam_j: Camera, ellipse_i: np.ndarray, ellipse_j: np.ndarray) -> float:
    """Disagreement of the two views' tangent epipolar planes, as a fraction of their angular width (0: exact).

    Returns 0 when the test cannot be made (the baseline passes through the object's viewing cone:
    fewer than two tangent planes in a view, or coincident camera centres).
    """
    from quadric_slam.ellipse import ellipse_to_dual_conic

    o_i, o_j = cam_i.center, cam_j.center
    base = o_j - o_i
    length = float(np.linalg.norm(base))
    if length < 1e-12:
        return 0.0
    bhat = base / length
    u = np.cross(bhat, [1.0, 0.0, 0.0] if abs(bhat[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(bhat, u)
    pi_a = np.append(u, -u @ o_i)
    pi_b = np.append(v, -v @ o_i)
    roots = []
    for cam, e in ((cam_i, ellipse_i), (cam_j, ellipse_j)):
        r = _form_roots(_pencil_form(cam, ellipse_to_dual_conic(np.asarray(e, float)), pi_a, pi_b))
        if r is None:
            return 0.0
        roots.append(r)
    (a1, a2), (b1, b2) = roots
    width = max(abs(float(_angle_mod_pi(a1 - a2))), abs(float(_angle_mod_pi(b1 - b2))), 1e-12)
    straight = max(abs(float(_angle_mod_pi(a1 - b1))), abs(float(_angle_mod_pi(a2 - b2))))
    crossed = max(abs(float(_angle_mod_pi(a1 - b2))), abs(float(_angle_mod_pi(a2 - b1))))
    return min(straight, crossed) / width


def tangency_passes(cam_i: Camera, cam_j: Camera, ellipse_i: np.ndarray, ellipse_j: np.ndarray,
                    config: VerificationConfig) -> bool:
    """Two detections pass the epipolar tangency test: discrepancy <= :func:`tangency_gate`."""
    gate = tangency_gate(ellipse_i, ellipse_j, config)
    return epipolar_tangency_discrepancy(cam_i, cam_j, ellipse_i, ellipse_j) <= gate


def tangency_gate(ellipse_i: np.ndarray, ellipse_j: np.ndarray, config: VerificationConfig) -> float:
    """The two-view test's gate ``tangency_rel + tangency_tol_px / (2 s)``, ``s`` the smaller mean radius (px)."""
    s = min(float(np.sqrt(ellipse_i[2] * ellipse_i[3])), float(np.sqrt(ellipse_j[2] * ellipse_j[3])))
    return config.tangency_rel + config.tangency_tol_px / (2 * s)


# ----------------------------------------------------------------------------- tracks


@dataclass
class _Fit:
    ellipsoid: Ellipsoid | None
    misfit: dict[int, float]  # view -> m
    cost: float


class TrackVerifier:
    """Fits and repairs tracks over the views' detections (see the module docstring)."""

    def __init__(self, cameras: list[Camera], ellipses: list[np.ndarray], config: VerificationConfig | None = None):
        self.cameras = cameras
        self.ellipses = [np.asarray(e, float).reshape(-1, 5) for e in ellipses]
        self.config = config or VerificationConfig()
        self.trees = [cKDTree(e[:, :2]) if len(e) else None for e in self.ellipses]
        self.stack = CameraStack.of(cameras)

    def fit(self, track: dict[int, int]) -> _Fit:
        """Closed-form ellipsoid of a track (>= 3 views) and its members' misfits; cost = sum min(m^2, 1)."""
        views = sorted(track)
        if len(views) < 3:
            return _Fit(None, {v: 0.0 for v in views}, 0.0)
        cams = [self.cameras[v] for v in views]
        ell = np.stack([self.ellipses[v][track[v]] for v in views])
        sub = self.stack.take(views)
        try:
            e = initialize_ellipsoid(cams, ell, camera_stack=sub)
        except GeometryError:
            return _Fit(None, {v: 1.0 for v in views}, float(len(views)))
        m = misfits(member_residuals(sub.P, ell, e), ell, self.config)
        return _Fit(e, dict(zip(views, m.tolist())), float(np.minimum(m * m, 1.0).sum()))

    def fit_all(self, tracks: list[dict[int, int]]) -> list[_Fit]:
        """:meth:`fit` of every track; tracks of the same view count (>= 3) share one batched closed-form solve
        (:func:`fusion.initialization.initialize_ellipsoids_common`), and those it leaves to the one-track solve
        (another path than the common one) take :meth:`fit`."""
        fits: list[_Fit | None] = [None] * len(tracks)
        by_count: dict[int, list[int]] = {}
        for ti, tr in enumerate(tracks):
            if len(tr) >= 3:
                by_count.setdefault(len(tr), []).append(ti)
        for group in by_count.values():
            views = np.array([sorted(tracks[ti]) for ti in group], np.int64)
            ell = np.stack([np.stack([self.ellipses[v][tracks[ti][v]] for v in vs])
                            for ti, vs in zip(group, views.tolist())])
            solved = initialize_ellipsoids_common(self.stack, views, ell)
            for ti, vs, e_obs, e in zip(group, views.tolist(), ell, solved):
                if e is not None:
                    m = misfits(member_residuals(self.stack.P[vs], e_obs, e), e_obs, self.config)
                    fits[ti] = _Fit(e, dict(zip(vs, m.tolist())), float(np.minimum(m * m, 1.0).sum()))
        return [f if f is not None else self.fit(tr) for f, tr in zip(fits, tracks)]

    def _two_view_ok(self, track: dict[int, int]) -> bool:
        (vi, di), (vj, dj) = sorted(track.items())
        return tangency_passes(self.cameras[vi], self.cameras[vj], self.ellipses[vi][di], self.ellipses[vj][dj],
                               self.config)

    def verify(self, tracks: list[dict[int, int]],
               free: list[np.ndarray]) -> tuple[list[dict[int, int]], list[Ellipsoid | None]]:
        """Repair, merge and test ``tracks``; ``free[v]`` marks the detections open to association.

        Returns the tracks (each with >= 2 views) and, per track, its fitted ellipsoid
        (None for two-view tracks or a failed fit).
        """
        tracks = [dict(t) for t in tracks]
        fits = self.fit_all(tracks)
        owner = self._owners(tracks)
        order = sorted(range(len(tracks)), key=lambda t: -max(fits[t].misfit.values(), default=0.0))
        for t in order:
            for _ in range(self.config.max_moves_per_track):
                if not self._worth_repairing(fits[t]):
                    break
                if not self._best_move(t, tracks, fits, owner, free):
                    break
        tracks, fits = self._merge(tracks, fits)
        tracks, fits = self._prune_three_view(tracks, fits)
        keep_t, keep_e = [], []
        for t, f in zip(tracks, fits):
            if len(t) < 2:
                continue
            if len(t) == 2 and not self._two_view_ok(t):
                continue
            keep_t.append(t)
            keep_e.append(f.ellipsoid)
        return keep_t, keep_e

    def _worth_repairing(self, fit: _Fit) -> bool:
        """A member does not fit (misfit > 1), or (misfit > ``repair_above``) the track has few views or one
        member stands out (worst misfit > ``outlier_ratio`` x the median): only then are moves tried."""
        m = np.array(list(fit.misfit.values()))
        if len(m) < 3 or m.max() <= self.config.repair_above:
            return False
        return bool(m.max() > 1.0 or len(m) <= self.config.few_views
                    or m.max() > self.config.outlier_ratio * np.median(m))

    def _owners(self, tracks: list[dict[int, int]]) -> list[dict[int, int]]:
        owner: list[dict[int, int]] = [dict() for _ in self.cameras]
        for ti, tr in enumerate(tracks):
            for v, d in tr.items():
                owner[v][d] = ti
        return owner

    def _best_move(self, t: int, tracks, fits, owner, free) -> bool:
        """Apply the single move (swap / replace / evict in the worst-fitting view) that lowers the cost most."""
        track = tracks[t]
        worst = sorted(track, key=lambda v: -fits[t].misfit.get(v, 0.0))
        best = None  # (gain, kind, view, other track or detection, new fits)
        for v in worst[:2]:
            if fits[t].misfit.get(v, 0.0) <= self.config.repair_above:
                break
            d = track[v]
            e_d = self.ellipses[v][d]
            radius = self.config.tol_px + self.config.ambiguity_rel * float(np.sqrt(e_d[2] * e_d[3]))
            dist, idx = self.trees[v].query(e_d[:2], k=min(self.config.neighbours + 1, self.trees[v].n),
                                            distance_upper_bound=radius)
            cands = [int(c) for c, dd in zip(np.atleast_1d(idx), np.atleast_1d(dist))
                     if np.isfinite(dd) and c != d and free[v][c]]
            for c in self._closer_to_fit(fits[t].ellipsoid, v, d, cands):
                u = owner[v].get(c)
                if u is None:  # replace with an unassigned detection (the old one becomes unassigned)
                    new = dict(track)
                    new[v] = c
                    fn = self.fit(new)
                    gain = fits[t].cost - fn.cost
                    cand = (gain, "replace", v, c, fn, None)
                else:
                    if u == t:
                        continue
                    new_t, new_u = dict(track), dict(tracks[u])
                    new_t[v], new_u[v] = c, d
                    ft, fu = self.fit(new_t), self.fit(new_u)
                    gain = fits[t].cost + fits[u].cost - ft.cost - fu.cost
                    cand = (gain, "swap", v, u, ft, fu)
                if gain > 1e-9 and (best is None or gain > best[0]):
                    best = cand
            if len(track) > 3 and fits[t].misfit.get(v, 0.0) > 1.0:
                new = {k: x for k, x in track.items() if k != v}
                fn = self.fit(new)
                gain = fits[t].cost - fn.cost - 1.0
                if gain > 1e-9 and (best is None or gain > best[0]):
                    best = (gain, "evict", v, None, fn, None)
        if best is None:
            return False
        _, kind, v, other, fn, fu = best
        d = track[v]
        if kind == "replace":
            del owner[v][d]
            track[v] = other
            owner[v][other] = t
        elif kind == "swap":
            c = tracks[other][v]
            track[v], tracks[other][v] = c, d
            owner[v][c], owner[v][d] = t, other
            fits[other] = fu
        else:
            del owner[v][d]
            del track[v]
        fits[t] = fn
        return True

    def _closer_to_fit(self, e: Ellipsoid | None, view: int, d: int, cands: list[int]) -> list[int]:
        """The candidates that fit the track's current ellipsoid within ``screen_misfit`` (or better than the
        member itself): a cheap screen, only those are worth a refit. The current fit is pulled by the
        wrong member, so the right candidate's misfit under it is not small, only not far."""
        if e is None or not cands:
            return cands
        ell = self.ellipses[view][[d, *cands]]
        proj = np.broadcast_to(self.stack.P[view], (len(ell), 3, 4))
        m = misfits(member_residuals(proj, ell, e), ell, self.config)
        return [c for c, mc in zip(cands, m[1:]) if mc <= max(self.config.screen_misfit, m[0])]

    def pair_discrepancies(self, track: dict[int, int]) -> np.ndarray:
        """For a three-view track (views sorted): per member ``i``, the tangency discrepancy of the pair of the
        other two, as a fraction of that pair's two-view gate (:func:`tangency_passes`: <= 1 passes)."""
        views = sorted(track)
        ell = [self.ellipses[v][track[v]] for v in views]
        out = np.empty(3)
        for i, (a, b) in enumerate(((1, 2), (0, 2), (0, 1))):
            out[i] = (epipolar_tangency_discrepancy(self.cameras[views[a]], self.cameras[views[b]], ell[a], ell[b])
                      / tangency_gate(ell[a], ell[b], self.config))
        return out

    def _prune_three_view(self, tracks, fits):
        """Three-view tracks that fit badly (worst misfit > ``prune_misfit``) lose the member whose absence leaves
        the most consistent pair, when that pair passes at ``prune_pair_pass`` of its gate. The closed form is pulled
        by a foreign member, so the worst misfit often sits on a right one; the pairs point at the foreign one (on
        the validation scenes the pair rule names the foreign member of 27 of 35 such tracks, the worst misfit 8)."""
        if not np.isfinite(self.config.prune_misfit):
            return tracks, fits
        for t, (track, fit) in enumerate(zip(tracks, fits)):
            if len(track) != 3 or max(fit.misfit.values()) <= self.config.prune_misfit:
                continue
            r = self.pair_discrepancies(track)
            i = int(np.argmin(r))
            if r[i] <= self.config.prune_pair_pass:
                v = sorted(track)[i]
                tracks[t] = {k: x for k, x in track.items() if k != v}
                fits[t] = self.fit(tracks[t])
        return tracks, fits

    def _merge(self, tracks, fits):
        """Merge pairs of tracks in disjoint views whose fitted ellipsoids have nearly the same centre."""
        have = [i for i, f in enumerate(fits) if f.ellipsoid is not None]
        if len(have) < 2:
            return tracks, fits
        centers = np.stack([fits[i].ellipsoid.center for i in have])
        radii = np.array([float(np.exp(np.mean(np.log(fits[i].ellipsoid.radii)))) for i in have])
        tree = cKDTree(centers)
        pairs = tree.query_pairs(r=float(self.config.merge_center_fraction * radii.max()))
        gone: set[int] = set()
        for a, b in sorted(pairs):
            ia, ib = have[a], have[b]
            if ia in gone or ib in gone or set(tracks[ia]) & set(tracks[ib]):
                continue
            if (np.linalg.norm(centers[a] - centers[b])
                    > self.config.merge_center_fraction * 0.5 * (radii[a] + radii[b])):
                continue
            merged = {**tracks[ia], **tracks[ib]}
            fm = self.fit(merged)
            if max(fm.misfit.values()) <= 1.0:
                tracks[ia], fits[ia] = merged, fm
                gone.add(ib)
        keep = [i for i in range(len(tracks)) if i not in gone]
        return [tracks[i] for i in keep], [fits[i] for i in keep]
