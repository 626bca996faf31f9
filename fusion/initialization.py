"""Closed-form ellipsoid from multi-view ellipses: the dual-space linear solve of Rubino et al.

(3D Object Localization from Multi-view Image Detections, TPAMI 2018.) Each view ``j`` with camera
``P_j`` and detected dual conic ``C*_j`` gives ``beta_j vech(C*_j) = G_j vech(Q*)`` (6 equations), where
``G_j`` (6x10) is the linear map ``vech(Q*) -> vech(P_j Q* P_j^T)``. Stacking the views gives a
homogeneous system in the 10 entries of ``vech(Q*)`` and one scale ``beta_j`` per view, solved by SVD.

Conditioning (Hartley-style):

- image, per view: ``H_j`` moves the ellipse centre to the origin and scales by
  ``1 / sqrt((a^2 + b^2) / 2)`` (unit size); ``P_j <- H_j P_j`` and ``C*_j <- H_j C*_j H_j^T``;
- world: ``X' = (X - t) / sigma`` with ``t`` the object's rough centre (least-squares intersection of
  the rays through the ellipse centres) and ``sigma`` the RMS distance of the camera centres from it
  (>= 3 views; on random noisy scenes this beat both the camera centroid and the object's own size as
  the frame), or the object's rough radius (two views: mean over views of ``depth * sqrt(a b) / f``,
  so that the sphere prior below is a unit sphere at the origin); ``P_j <- P_j Tw^-1``;
- each ``P_j`` and ``vech(C*_j)`` is scaled to unit norm, and the off-diagonal entries of every
  ``vech`` are weighted by sqrt(2) (the equations' residual is then a Frobenius norm).

Nearest valid ellipsoid: ``Q*`` is normalised to ``Q*[3,3] = -1``; the shape matrix
``Q*[:3,:3] + c c^T`` is eigen-decomposed and its eigenvalues clamped to at least
``(MIN_RADIUS_FRACTION * largest radius)^2``. The ellipsoid must lie wholly in front of every camera
that saw it (``min_depth > 0``): if not, its radii are shrunk (uniformly, to 0.9 of the largest scale
that keeps it in front of every camera); if the solve gave no ellipsoid at all (``Q*[3,3] ~ 0`` or no
positive eigenvalue) or its centre is behind a camera, it falls back to a sphere at the triangulated
centre with the rough radius (also shrunk if needed). :func:`initialize_ellipsoid_detailed` tells
which path was taken.

Ill-conditioned fits (>= 3 views): when the free solution gives no ellipsoid, needs its eigenvalues
clamped, or is flatter than ``MAX_LINEAR_ASPECT`` (a narrow baseline leaves the radius along the
viewing direction almost free, and noise sends it to zero), the solve is repeated in the two-view
form below, with the ridge toward the rough sphere (method ``'linear-regularised'``), and if that is
still clamped or flatter than the limit, the sphere fallback; exact ellipses of a real ellipsoid
never take this path (their solution is the ellipsoid itself).

Two views leave a one-parameter family of dual quadrics tangent to both viewing cones. With
``allow_two_views`` the member closest (in normalised ``vech`` terms) to the rough sphere is taken:
the solve fixes ``Q*'[3,3] = -1`` and adds the ridge ``TWO_VIEW_RIDGE * |vech(Q*') - vech(diag(1,1,1,-1))|``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from quadric_slam.camera import Camera, triangulate_rays
from quadric_slam.ellipse import ellipse_to_dual_conic, normalize_ellipses
from quadric_slam.ellipsoid import Ellipsoid
from quadric_slam.errors import GeometryError
from quadric_slam.projection import project_dual_quadrics

MIN_RADIUS_FRACTION = 1e-2  # eigenvalue clamp: no radius below 1 % of the largest
TWO_VIEW_RIDGE = 0.01  # weight of the sphere prior in the two-view solve (normalised units)
SHRINK_MARGIN = 0.9  # shrunk ellipsoids keep 10 % of the distance to the nearest camera plane
DEFAULT_MIN_RAY_ANGLE_DEG = 0.5  # viewing rays closer to parallel than this are degenerate
MAX_LINEAR_ASPECT = 8.0  # a >= 3-view linear solution flatter than this (largest / smallest radius) is ill-conditioned

_IU4 = np.triu_indices(4)
_IU3 = np.triu_indices(3)
_W3 = np.where(_IU3[0] == _IU3[1], 1.0, np.sqrt(2.0))  # sqrt(2) on the off-diagonal vech entries


def _quadric_basis() -> np.ndarray:
    """The 10 symmetric 4x4 matrices ``E_k`` with ``Q = sum_k vech(Q)_k E_k``."""
    basis = np.zeros((10, 4, 4))
    for k, (i, j) in enumerate(zip(*_IU4)):
        basis[k, i, j] = basis[k, j, i] = 1.0
    return basis


QUADRIC_BASIS = _quadric_basis()
_VECH_SPHERE = np.diag([1.0, 1.0, 1.0, -1.0])[_IU4]


def vech_quadric(q: np.ndarray) -> np.ndarray:
    """``vech`` (..., 10) of symmetric 4x4 matrices (upper triangle, row by row)."""
    return np.asarray(q, float)[..., _IU4[0], _IU4[1]]


def unvech_quadric(v: np.ndarray) -> np.ndarray:
    """The symmetric 4x4 matrix of a ``vech`` 10-vector."""
    return np.einsum("k,kij->ij", np.asarray(v, float), QUADRIC_BASIS)


def projection_maps(p: np.ndarray) -> np.ndarray:
    """``G`` (N, 6, 10): the linear maps ``vech(Q*) -> vech(P_j Q* P_j^T)`` for cameras ``P`` (N, 3, 4)."""
    pqp = np.einsum("nij,kjl,nml->nkim", p, QUADRIC_BASIS, p)  # (N, 10, 3, 3)
    return np.swapaxes(pqp[..., _IU3[0], _IU3[1]], 1, 2)


@dataclass
class InitializationResult:
    """The initial ellipsoid and how it was found.

    ``method``: ``'linear'`` (the SVD solve, possibly with clamped eigenvalues), ``'linear-shrunk'``
    (radii shrunk to keep it in front of every camera), ``'linear-regularised'`` (``-shrunk``) (the
    ridge solve of an ill-conditioned fit), ``'sphere-fallback'`` (triangulated centre, rough radius).
    ``clamped``: eigenvalues were clamped. ``singular_values``: of the normalised system.
    """

    ellipsoid: Ellipsoid
    method: str
    clamped: bool
    singular_values: np.ndarray
    rough_center: np.ndarray
    rough_radius: float


@dataclass
class CameraStack:
    """The arrays of N cameras the solve needs, computed once: ``K`` (N, 3, 3), ``P`` (N, 3, 4),
    ``world_to_camera`` (N, 4, 4), ``camera_to_world`` (N, 4, 4) and the centres (N, 3), metres.

    Build it with :meth:`of`; :meth:`take` selects views (a caller fitting many tracks over the same
    views builds one stack and takes each track's views, instead of re-inverting every pose)."""

    K: np.ndarray
    P: np.ndarray
    world_to_camera: np.ndarray
    camera_to_world: np.ndarray
    centers: np.ndarray

    @classmethod
    def of(cls, cameras: list[Camera]) -> "CameraStack":
        k = np.stack([np.asarray(c.K, float) for c in cameras])
        c2w = np.stack([np.asarray(c.camera_to_world, float) for c in cameras])
        rot_t = np.swapaxes(c2w[:, :3, :3], 1, 2)
        w2c = np.zeros_like(c2w)
        w2c[:, :3, :3] = rot_t
        w2c[:, :3, 3] = -np.einsum("nij,nj->ni", rot_t, c2w[:, :3, 3])
        w2c[:, 3, 3] = 1.0
        return cls(k, k @ w2c[:, :3, :], w2c, c2w, c2w[:, :3, 3].copy())

    def take(self, idx) -> "CameraStack":
        idx = np.asarray(idx, np.int64)
        return CameraStack(self.K[idx], self.P[idx], self.world_to_camera[idx], self.camera_to_world[idx],
                           self.centers[idx])

    def __len__(self) -> int:
        return len(self.K)

    def depths(self, points: np.ndarray) -> np.ndarray:
        """Camera depth ``z`` in each camera of one world point (3,): (N,); or of K points (K, 3): (N, K)."""
        p = np.asarray(points, float)
        z = np.moveaxis(np.tensordot(p, self.world_to_camera[:, 2, :3], axes=([-1], [1])), -1, 0)
        return z + self.world_to_camera[:, 2, 3].reshape(-1, *([1] * (p.ndim - 1)))


def _viewing_rays(cams: CameraStack, ellipses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Origins (N, 3) and unit world directions (N, 3) of the rays through the ellipse centres."""
    homog = np.concatenate([ellipses[:, :2], np.ones((len(ellipses), 1))], axis=1)
    d_cam = np.linalg.solve(cams.K, homog[:, :, None])[:, :, 0]
    d = np.einsum("nij,nj->ni", cams.camera_to_world[:, :3, :3], d_cam)
    return cams.centers, d / np.linalg.norm(d, axis=1, keepdims=True)


def _check_ray_geometry(directions: np.ndarray, min_ray_angle_deg: float) -> None:
    cross = np.cross(directions[:, None, :], directions[None, :, :])
    max_sin = float(np.sqrt((cross**2).sum(-1)).max())
    if max_sin < np.sin(np.radians(min_ray_angle_deg)):
        raise GeometryError(
            "degenerate geometry: all cameras lie on one ray through the object "
            f"(the viewing rays through the ellipse centres are parallel within {min_ray_angle_deg:g} deg)"
        )


def _world_normalisation(center: np.ndarray, scale: float) -> np.ndarray:
    """``Tw`` (4x4) with ``X' = Tw X = (X - center) / scale``."""
    tw = np.eye(4)
    tw[:3, :3] /= scale
    tw[:3, 3] = -center / scale
    return tw


def _image_normalisation(e: np.ndarray) -> np.ndarray:
    """``H`` (N, 3, 3) moving each ellipse's centre to the origin and scaling it to unit size."""
    s = np.sqrt(0.5 * (e[:, 2] ** 2 + e[:, 3] ** 2))
    h = np.zeros((len(e), 3, 3))
    h[:, 0, 0] = h[:, 1, 1] = 1.0 / s
    h[:, :2, 2] = -e[:, :2] / s[:, None]
    h[:, 2, 2] = 1.0
    return h


def _linear_system(cams: CameraStack, ellipses: np.ndarray, tw_inv: np.ndarray) -> np.ndarray:
    """The stacked normalised system (6N, 10 + N) over ``(vech(Q*'), beta_1..beta_N)``."""
    n = len(cams)
    h = _image_normalisation(ellipses)
    p = h @ cams.P @ tw_inv
    p /= np.linalg.norm(p, axis=(1, 2), keepdims=True)
    unit = ellipses.copy()
    unit[:, :2] = 0.0
    unit[:, 2:4] /= np.sqrt(0.5 * (ellipses[:, 2] ** 2 + ellipses[:, 3] ** 2))[:, None]
    c = ellipse_to_dual_conic(unit)[:, _IU3[0], _IU3[1]] * _W3  # (N, 6)
    c /= np.linalg.norm(c, axis=1, keepdims=True)
    g = projection_maps(p) * _W3[None, :, None]  # (N, 6, 10)
    system = np.zeros((6 * n, 10 + n))
    system[:, :10] = g.reshape(6 * n, 10)
    rows = np.arange(6 * n)
    system[rows, 10 + rows // 6] = -c.reshape(-1)
    return system


def _solve_homogeneous(system: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    _, sv, vt = np.linalg.svd(system, full_matrices=False)  # thin SVD: same last singular vector, ~100x faster
    return vt[-1, :10], sv


def _solve_two_view(system: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minimise ``|A w|^2 + ridge^2 |q - q_sphere|^2`` with ``q[9] = Q*'[3,3] = -1`` fixed."""
    n_unk = system.shape[1]
    free = [k for k in range(n_unk) if k != 9]
    ridge = np.zeros((10, n_unk))
    ridge[np.arange(10), np.arange(10)] = TWO_VIEW_RIDGE
    a = np.vstack([system, ridge])
    rhs = np.concatenate([np.zeros(len(system)), TWO_VIEW_RIDGE * _VECH_SPHERE])
    rhs = rhs - a[:, 9] * -1.0
    sol, *_ = np.linalg.lstsq(a[:, free], rhs, rcond=None)
    w = np.empty(n_unk)
    w[free] = sol
    w[9] = -1.0
    return w[:10], np.linalg.svd(system, compute_uv=False)


def _shrink_to_front(center: np.ndarray, shape: np.ndarray, cams: CameraStack) -> float:
    """Largest factor ``k <= 1`` (times the margin) of the radii keeping the ellipsoid in front of all cameras."""
    n = cams.world_to_camera[:, 2, :3]  # world direction of each camera's +z axis
    depth = cams.depths(center)
    support = np.sqrt(np.einsum("ni,ij,nj->n", n, shape, n))
    over = support >= depth
    return float(min(1.0, np.min(SHRINK_MARGIN * depth[over] / support[over]))) if over.any() else 1.0


def _all_in_front(e: Ellipsoid, cams: CameraStack) -> bool:
    """The ellipsoid projects into every camera: wholly in front of each camera plane (so no camera centre lies
    inside it), the validity rule of :mod:`quadric_slam.projection`."""
    return bool(np.all(project_dual_quadrics(cams.P, e.dual_quadric()).valid))


def initialize_ellipsoid_detailed(
    cameras: list[Camera],
    ellipses: np.ndarray,
    *,
    allow_two_views: bool = True,
    min_ray_angle_deg: float = DEFAULT_MIN_RAY_ANGLE_DEG,
    max_aspect: float = MAX_LINEAR_ASPECT,
    camera_stack: CameraStack | None = None,
) -> InitializationResult:
    """:func:`initialize_ellipsoid` with the path taken and the diagnostics (see the module docstring).

    ``camera_stack``: the cameras' arrays, if the caller has them (``CameraStack.of(cameras)``)."""
    ell = np.asarray(ellipses, float)
    if ell.ndim != 2 or ell.shape[1] != 5:
        raise ValueError(f"ellipses must have shape (N, 5), got {ell.shape}")
    if len(cameras) != len(ell):
        raise ValueError(f"{len(cameras)} cameras but {len(ell)} ellipses (one ellipse per camera)")
    n = len(cameras)
    if n < 2:
        raise GeometryError(f"needs at least 2 views, got {n}")
    if n == 2 and not allow_two_views:
        raise GeometryError("needs at least 3 views for the closed-form solve (2 given, allow_two_views=False)")
    ell = normalize_ellipses(ell)
    cams = camera_stack if camera_stack is not None else CameraStack.of(cameras)

    origins, dirs = _viewing_rays(cams, ell)
    _check_ray_geometry(dirs, min_ray_angle_deg)
    rough_center = triangulate_rays(origins, dirs)
    depths = cams.depths(rough_center)
    if np.any(depths <= 0):
        raise GeometryError("degenerate geometry: the viewing rays through the ellipse centres meet behind a camera")
    focal = np.sqrt(cams.K[:, 0, 0] * cams.K[:, 1, 1])
    rough_radius = float(np.mean(depths * np.sqrt(ell[:, 2] * ell[:, 3]) / focal))

    world_scale = rough_radius if n == 2 else float(np.sqrt(np.mean(np.sum((origins - rough_center) ** 2, axis=1))))
    tw = _world_normalisation(rough_center, world_scale)
    tw_inv = np.linalg.inv(tw)
    system = _linear_system(cams, ell, tw_inv)
    q_vech, sv = _solve_two_view(system) if n == 2 else _solve_homogeneous(system)
    out = _ellipsoid_from_solution(tw_inv @ unvech_quadric(q_vech) @ tw_inv.T, cams)
    if n > 2 and (out is None or out[1] or out[0].radii.max() > max_aspect * out[0].radii.min()):
        # ill-conditioned: the free solution is no ellipsoid, or a clamped / implausibly flat one (a narrow
        # baseline leaves the depth-direction radius almost free). Fall back to the regularised solve,
        # in normalised units centred on the rough sphere (the two-view solve's ridge toward it).
        tw_r = _world_normalisation(rough_center, rough_radius)
        tw_r_inv = np.linalg.inv(tw_r)
        q_vech_r, _ = _solve_two_view(_linear_system(cams, ell, tw_r_inv))
        reg = _ellipsoid_from_solution(tw_r_inv @ unvech_quadric(q_vech_r) @ tw_r_inv.T, cams)
        if reg is not None and not reg[1] and reg[0].radii.max() <= max_aspect * reg[0].radii.min():
            return InitializationResult(reg[0], "linear-regularised" + reg[2], False, sv, rough_center, rough_radius)
        out = None  # not even the regularised solve gives a plausible ellipsoid: the sphere
    if out is None:
        sphere = Ellipsoid(rough_center, np.full(3, rough_radius), np.eye(3))
        k = _shrink_to_front(rough_center, sphere.shape_matrix, cams)
        sphere = Ellipsoid(rough_center, np.full(3, rough_radius * k), np.eye(3))
        return InitializationResult(sphere, "sphere-fallback", False, sv, rough_center, rough_radius)
    return InitializationResult(out[0], "linear" + out[2], out[1], sv, rough_center, rough_radius)


def _ellipsoid_from_solution(q: np.ndarray, cams: CameraStack) -> tuple[Ellipsoid, bool, str] | None:
    """The nearest valid ellipsoid to a solved ``Q*`` (world), whether eigenvalues were clamped, and
    ``''`` or ``'-shrunk'``; None when ``Q*`` gives no ellipsoid in front of the cameras."""
    scale = -q[3, 3]
    if not np.all(np.isfinite(q)) or abs(scale) < 1e-12 * np.abs(q).max():
        return None
    q = q / scale
    center = -q[:3, 3]
    shape = q[:3, :3] + np.outer(center, center)
    shape = 0.5 * (shape + shape.T)
    w, v = np.linalg.eigh(shape)
    if w[-1] <= 0 or not np.all(np.isfinite(w)):
        return None
    floor = (MIN_RADIUS_FRACTION**2) * w[-1]
    clamped = bool(w[0] < floor)
    w = np.maximum(w, floor)
    if np.any(cams.depths(center) <= 0):
        return None
    order = np.argsort(w)[::-1]
    w, v = w[order], v[:, order]
    if np.linalg.det(v) < 0:
        v[:, 2] = -v[:, 2]
    radii = np.sqrt(w)
    ellipsoid = Ellipsoid(center, radii, v)
    if _all_in_front(ellipsoid, cams):
        return ellipsoid, clamped, ""
    k = _shrink_to_front(center, ellipsoid.shape_matrix, cams)
    ellipsoid = Ellipsoid(center, radii * k, v)
    return (ellipsoid, clamped, "-shrunk") if _all_in_front(ellipsoid, cams) else None


def initialize_ellipsoid(
    cameras: list[Camera],
    ellipses: np.ndarray,
    *,
    allow_two_views: bool = True,
    min_ray_angle_deg: float = DEFAULT_MIN_RAY_ANGLE_DEG,
    camera_stack: CameraStack | None = None,
) -> Ellipsoid:
    """Closed-form ellipsoid (metres) from one ellipse per camera, ``ellipses`` (N, 5) in pixels/radians.

    Needs >= 3 views for the exact linear solve; two views give the regularised solution (see the
    module docstring) unless ``allow_two_views=False``. Raises :class:`GeometryError` with a message
    for fewer than 2 views, or degenerate geometry (all cameras on one ray through the object, rays
    meeting behind a camera); ``min_ray_angle_deg`` is the widest angle between the viewing rays
    through the ellipse centres that still counts as "one ray". The result lies wholly in front of
    every camera.
    """
    return initialize_ellipsoid_detailed(
        cameras, ellipses, allow_two_views=allow_two_views, min_ray_angle_deg=min_ray_angle_deg,
        camera_stack=camera_stack
    ).ellipsoid


def initialize_ellipsoids_common(
    stack: CameraStack,
    views: np.ndarray,
    ellipses: np.ndarray,
    *,
    min_ray_angle_deg: float = DEFAULT_MIN_RAY_ANGLE_DEG,
    max_aspect: float = MAX_LINEAR_ASPECT,
) -> list[Ellipsoid | None]:
    """:func:`initialize_ellipsoid` of T tracks of the same view count n >= 3 at once, where it takes the common
    path (the free linear solve gives a well-conditioned ellipsoid, method ``'linear'`` unclamped and unshrunk);
    None for a track that takes any other path (a :class:`GeometryError`, the regularised solve, shrinking, the
    sphere fallback): the caller solves those one by one. ``views`` (T, n) indexes ``stack``; ``ellipses`` (T, n, 5).

    The same arithmetic as the one-track solve, batched over the tracks (numpy's stacked ``svd``, ``eigh``,
    ``solve`` and ``inv``), so the ellipsoids agree with :func:`initialize_ellipsoid`'s to rounding.
    """
    views = np.asarray(views, np.int64)
    t, n = views.shape
    if n < 3:
        raise ValueError(f"the batched solve needs >= 3 views per track, got {n}")
    out: list[Ellipsoid | None] = [None] * t
    if t == 0:
        return out
    raw = np.asarray(ellipses, float).reshape(t, n, 5)
    sane = np.all(np.isfinite(raw), axis=(1, 2)) & np.all(raw[..., 2:4] > 0, axis=(1, 2))
    if not sane.all():  # normalize_ellipses raises for these: the one-track solve reports them
        idx = np.flatnonzero(sane)
        for i, e in zip(idx.tolist(), initialize_ellipsoids_common(stack, views[idx], raw[idx], max_aspect=max_aspect,
                                                                    min_ray_angle_deg=min_ray_angle_deg)):
            out[i] = e
        return out
    ell = normalize_ellipses(raw.reshape(t * n, 5))
    cams = stack.take(views.reshape(-1))  # (T n) cameras
    origins, dirs = _viewing_rays(cams, ell)
    origins, dirs = origins.reshape(t, n, 3), dirs.reshape(t, n, 3)  # (the rough radius only serves the other paths)
    cross = np.cross(dirs[:, :, None, :], dirs[:, None, :, :])
    good = np.sqrt((cross**2).sum(-1)).max(axis=(1, 2)) >= np.sin(np.radians(min_ray_angle_deg))
    rough_center = np.stack([triangulate_rays(origins[i], dirs[i]) for i in range(t)])
    w2c = cams.world_to_camera.reshape(t, n, 4, 4)
    depths = np.stack([w2c[i, :, 2, :3] @ rough_center[i] for i in range(t)]) + w2c[:, :, 2, 3]
    good &= np.all(depths > 0, axis=1)
    k = cams.K.reshape(t, n, 3, 3)
    world_scale = np.sqrt(np.mean(np.sum((origins - rough_center[:, None, :]) ** 2, axis=2), axis=1))
    tw = np.zeros((t, 4, 4))
    tw[:, [0, 1, 2], [0, 1, 2]] = 1.0 / world_scale[:, None]
    tw[:, :3, 3] = -rough_center / world_scale[:, None]
    tw[:, 3, 3] = 1.0
    tw_inv = np.linalg.inv(tw)
    system = _linear_systems(cams, ell, tw_inv, t, n)
    _, _, vt = np.linalg.svd(system, full_matrices=False)
    q = tw_inv @ np.einsum("tk,kij->tij", vt[:, -1, :10], QUADRIC_BASIS) @ np.swapaxes(tw_inv, 1, 2)
    for i in np.flatnonzero(good):
        sub = CameraStack(k[i], cams.P.reshape(t, n, 3, 4)[i], w2c[i], cams.camera_to_world.reshape(t, n, 4, 4)[i],
                          cams.centers.reshape(t, n, 3)[i])
        sol = _ellipsoid_from_solution(q[i], sub)
        if sol is None or sol[1] or sol[2] or sol[0].radii.max() > max_aspect * sol[0].radii.min():
            continue  # not the common path: the caller's one-track solve takes it
        out[int(i)] = sol[0]
    return out


def _linear_systems(cams: CameraStack, ellipses: np.ndarray, tw_inv: np.ndarray, t: int, n: int) -> np.ndarray:
    """:func:`_linear_system` of T tracks of n views each (cameras and ellipses in track order), (T, 6n, 10 + n)."""
    h = _image_normalisation(ellipses)
    p = (h @ cams.P).reshape(t, n, 3, 4) @ tw_inv[:, None]
    p /= np.linalg.norm(p, axis=(2, 3), keepdims=True)
    unit = ellipses.copy()
    unit[:, :2] = 0.0
    unit[:, 2:4] /= np.sqrt(0.5 * (ellipses[:, 2] ** 2 + ellipses[:, 3] ** 2))[:, None]
    c = ellipse_to_dual_conic(unit)[:, _IU3[0], _IU3[1]] * _W3
    c /= np.linalg.norm(c, axis=1, keepdims=True)
    g = projection_maps(p.reshape(t * n, 3, 4)) * _W3[None, :, None]
    system = np.zeros((t, 6 * n, 10 + n))
    system[:, :, :10] = g.reshape(t, 6 * n, 10)
    rows = np.arange(6 * n)
    system[:, rows, 10 + rows // 6] = -c.reshape(t, 6 * n)
    return system
