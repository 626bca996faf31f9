"""Joint GTSAM refinement of many ellipsoids from their ellipse detections.

One factor graph holds every object. Object ``i`` has two variables: its pose ``q<i>``
(``gtsam.Pose3``: rotation R, columns are the axis directions, translation the centre) and its
log-radii ``r<i>`` (a 3-vector, ``radii = exp(r)``). Each detection is compared with the projection
``C* = P Q* P^T`` (:mod:`quadric_slam.projection`) in pixels, whitened by its sigma and wrapped in a
robust kernel; all detections of one object sit in one vectorised factor,
:func:`quadric_slam.quadric_factor.make_object_factor` (analytic Jacobians; the same error and linearised
system as one :func:`quadric_slam.quadric_factor.make_quadric_factor` per detection). Camera poses are
constants by default; with ``refine_poses=True`` each camera that saw something becomes a Pose3 variable
``x<j>`` with a ``PriorFactorPose3`` at its input pose.

Objects seen in at most ``radii_prior_max_detections`` (default 2) images get a weak prior on their
log-radii (at the initial log-radii, ``log_radii_prior_sigma``, default 1.0, i.e. a factor e on the
radii): two views fix a quadric only up to a one-parameter family, so without it the system is
singular (LM would wander along the family and Marginals would fail). Objects with more detections get
no prior, so exact data gives the exact ellipsoid. Set ``radii_prior_max_detections`` high to put the
prior on every object (it then biases an exact 3+-view solution by ~1e-6 m at sigma 1).

**Shape prior** (:class:`ShapePrior`, ``shape_prior=`` / ``shape_prior_objects=``): a Gaussian on the
log-radii ``s = log(radii)`` toward a plausible size and shape, replacing the prior above on the
objects it is put on. With ``m = mean(s)`` (the log of the geometric-mean radius) and ``d = s - m 1``
(the shape: ``d = 0`` is a sphere, ``exp(d_i - d_j)`` the axis ratios)::

    m ~ N(log(radius_m), size_sigma^2),   d ~ N(0, shape_sigma^2 (I - 1 1^T / 3))

i.e. ``s ~ N(log(radius_m) 1, Sigma)`` with ``Sigma`` in :meth:`ShapePrior.covariance`. It does not
depend on the order of the axes (the variable's radii are
unsorted) and is one ``gtsam.PriorFactorVector`` (linear, exact Jacobian: the identity). Its job is
the objects the views leave ill-posed (a narrow baseline leaves the radius along the viewing direction
almost free, and noise then drives it to zero, a disc): the prior keeps such an ellipsoid near a
plausible shape and the marginal covariance then shows the larger uncertainty. On well-posed objects
it costs a bias of about ``H^-1 Sigma^-1 (s - mu)`` (``H`` the data's information on ``s``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import gtsam
import numpy as np

from .camera import Camera
from .ellipsoid import Ellipsoid
from .shape_prior import ShapePrior
from .quadric_factor import (
    ObjectFactorBatch,
    ObjectObservations,
    make_object_factor,
    measurement_vectors,
    project_views,
    residual_sigmas,
)


@dataclass
class EllipseObservation:
    """One detection of an object: the image it was seen in, the ellipse, and its 1-sigma (or None)."""

    view: str  # image name (key into the cameras dict)
    ellipse: np.ndarray  # (5,) (cx, cy, a, b, theta), pixels / radians
    sigma: np.ndarray | None = None  # (5,) 1-sigma of (cx, cy, a, b, theta), or None -> default_sigma_px


@dataclass
class RefinementResult:
    """What :func:`refine_ellipsoids` returns (lists in the order of the input objects).

    - ``ellipsoids``: refined ellipsoids (radii in the order of the variables, not sorted).
    - ``covariances``: per object a 9x9 marginal covariance over ``(position (3, world frame, m),
      rotation (3, rotation vector in the ellipsoid's body frame: R' = R Exp(omega), rad),
      log-radii (3))``, or None when it could not be computed (indeterminate system, no
      detections, or ``compute_covariance=False``). GTSAM's own Pose3 tangent is ``(omega, v)`` with
      ``v`` in the body frame; it is reordered and ``v`` rotated to the world (``dc = R v``).
    - ``reprojection_rms_px``: per object ``sqrt(mean over its detections of |r|^2)`` where ``r`` is the
      unwhitened 5-vector residual (centre difference, and the Frobenius difference of the
      square-root shape matrices ``R diag(a, b) R^T``), in pixels. ``nan`` with no detections, ``inf``
      when a detection no longer projects (ellipsoid behind / around its camera).
    - ``camera_to_world``: the refined camera poses (equal to the input when ``refine_poses=False``).
    - ``iterations``, ``initial_error``, ``final_error``: Levenberg-Marquardt's iteration count and the
      graph's error (GTSAM's ``0.5 * sum of robust whitened squared residuals``, priors included) before
      and after.
    """

    ellipsoids: list[Ellipsoid]
    covariances: list[np.ndarray | None]
    reprojection_rms_px: list[float]
    camera_to_world: dict[str, np.ndarray]
    iterations: int
    initial_error: float
    final_error: float


def _pose_key(i: int) -> int:
    return gtsam.symbol("q", i)


def _radii_key(i: int) -> int:
    return gtsam.symbol("r", i)


def _camera_key(j: int) -> int:
    return gtsam.symbol("x", j)


def _orthonormal(r: np.ndarray) -> np.ndarray:
    """The nearest orthonormal matrix, made proper by negating the last column (an ellipsoid's axis
    sign is immaterial; camera rotations are validated as proper where they are read)."""
    u, _, vt = np.linalg.svd(np.asarray(r, float))
    out = u @ vt
    if np.linalg.det(out) < 0:
        out[:, 2] = -out[:, 2]
    return out


def _pose3(matrix4: np.ndarray) -> gtsam.Pose3:
    m = np.asarray(matrix4, float)
    return gtsam.Pose3(gtsam.Rot3(_orthonormal(m[:3, :3])), m[:3, 3].copy())


def _to_design_covariance(pose_cov: np.ndarray, cross: np.ndarray, radii_cov: np.ndarray,
                          rotation: np.ndarray) -> np.ndarray:
    """Reorder a GTSAM joint ``[(omega, v), s]`` covariance into ``(position (world), omega, s)``."""
    full = np.zeros((9, 9))
    full[:6, :6] = pose_cov
    full[:6, 6:] = cross
    full[6:, :6] = cross.T
    full[6:, 6:] = radii_cov
    jac = np.zeros((9, 9))
    jac[0:3, 3:6] = rotation  # dc = R v
    jac[3:6, 0:3] = np.eye(3)  # omega
    jac[6:9, 6:9] = np.eye(3)
    out = jac @ full @ jac.T
    return 0.5 * (out + out.T)


def _spd_or_none(cov: np.ndarray) -> np.ndarray | None:
    if not np.all(np.isfinite(cov)):
        return None
    w = np.linalg.eigvalsh(cov)
    return cov if w[0] > 0 else None


def _object_covariance(marginals: gtsam.Marginals, i: int, rotation: np.ndarray) -> np.ndarray | None:
    pk, rk = _pose_key(i), _radii_key(i)
    jm = marginals.jointMarginalCovariance(gtsam.KeyVector([pk, rk]))
    cov = _to_design_covariance(jm.at(pk, pk), jm.at(pk, rk), jm.at(rk, rk), rotation)
    return _spd_or_none(cov)


@dataclass
class _CameraArrays:
    """Each camera's ``world_to_camera`` (4x4) and ``K`` (3x3), computed once per solve, by image name."""

    world_to_camera: dict[str, np.ndarray]
    K: dict[str, np.ndarray]

    @classmethod
    def of(cls, cameras: dict[str, Camera], names: list[str]) -> "_CameraArrays":
        return cls({v: cameras[v].world_to_camera for v in names}, {v: np.asarray(cameras[v].K, float) for v in names})

    def stack(self, obs: list[EllipseObservation]) -> tuple[np.ndarray, np.ndarray]:
        """``world_to_camera`` (N, 4, 4) and ``K`` (N, 3, 3) of the detections' cameras."""
        return np.stack([self.world_to_camera[o.view] for o in obs]), np.stack([self.K[o.view] for o in obs])


def _object_observations(obs: list[EllipseObservation], arrays: _CameraArrays,
                         default_sigma_px: float) -> ObjectObservations:
    """One object's detections as its factor holds them (cameras, residual-space measurements and sigmas)."""
    sigmas = np.stack([residual_sigmas(o.ellipse, o.sigma, default_sigma_px) for o in obs])
    w2c, k_mat = arrays.stack(obs)
    return ObjectObservations(w2c, k_mat, measurement_vectors(np.stack([o.ellipse for o in obs])), sigmas)


def _reprojection_rms(poses: list[np.ndarray], log_radii: list[np.ndarray],
                      observations: list[list[EllipseObservation]], arrays: _CameraArrays) -> list[float]:
    """Per object ``sqrt(mean |r|^2)`` (pixels) of the unwhitened residuals of its detections, all objects in
    one vectorised projection; inf where a detection no longer projects, nan for an object without any."""
    counts = np.array([len(o) for o in observations], np.int64)
    flat = [ob for obs in observations for ob in obs]
    if not flat:
        return [math.nan] * len(observations)
    owner = np.repeat(np.arange(len(observations)), counts)
    proj = project_views(np.stack(poses)[owner], np.stack(log_radii)[owner], *arrays.stack(flat))
    r = proj.values - measurement_vectors(np.stack([o.ellipse for o in flat]))
    squared = np.where(proj.valid, np.sum(r * r, axis=1), 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt(np.bincount(owner, squared, minlength=len(observations)) / counts)
    # a detection the refined ellipsoid no longer projects into
    rms[np.bincount(owner, ~proj.valid, minlength=len(observations)) > 0] = math.inf
    return [float(x) for x in rms]


def _object_factors(active: list[int], observations: list[list[EllipseObservation]], arrays: _CameraArrays,
                    default_sigma_px: float, robust: str, robust_k: float,
                    cam_index: dict[str, int] | None) -> list[gtsam.CustomFactor]:
    """One factor per object in ``active`` holding all its detections: with variable cameras (``cam_index``
    given) :func:`make_object_factor` each, else one :class:`ObjectFactorBatch` evaluating them together."""
    obs = [_object_observations(observations[i], arrays, default_sigma_px) for i in active]
    if cam_index is None:
        if not active:
            return []
        return ObjectFactorBatch([(_pose_key(i), _radii_key(i)) for i in active], obs, robust, robust_k).factors()
    return [make_object_factor(_pose_key(i), _radii_key(i), o, robust, robust_k,
                               camera_pose_keys=[_camera_key(cam_index[d.view]) for d in observations[i]])
            for i, o in zip(active, obs)]


def refine_ellipsoids(
    initial: list[Ellipsoid],
    observations: list[list[EllipseObservation]],
    cameras: dict[str, Camera],
    *,
    refine_poses: bool = False,
    pose_prior_sigmas: tuple[float, float] = (0.01, 0.01),  # rad, m
    default_sigma_px: float = 1.0,
    robust: str = "huber",
    robust_k: float = 1.345,
    compute_covariance: bool = True,
    max_iterations: int = 100,
    log_radii_prior_sigma: float | None = 1.0,
    radii_prior_max_detections: int = 2,
    shape_prior: ShapePrior | None = None,
    shape_prior_objects: list[bool] | None = None,
    relative_error_tol: float = 1e-6,
    absolute_error_tol: float = 1e-12,
) -> RefinementResult:
    """Refine all ellipsoids jointly (one Levenberg-Marquardt solve) from their ellipse detections.

    ``observations[i]`` are object ``i``'s detections; their ``view`` names key ``cameras``.
    ``robust`` is ``'huber'``, ``'cauchy'`` or ``'none'`` with threshold ``robust_k`` (in whitened units).
    ``pose_prior_sigmas = (rotation rad, translation m)`` of each camera's pose prior (only used with
    ``refine_poses``). ``log_radii_prior_sigma`` (None: never) is the weak prior described in the
    module docstring, put on objects with at most ``radii_prior_max_detections`` detections.
    ``shape_prior`` (:class:`ShapePrior`) goes on the objects flagged in ``shape_prior_objects``
    (default: every object), replacing the initial-value prior there.
    ``relative_error_tol`` / ``absolute_error_tol`` / ``max_iterations`` stop Levenberg-Marquardt.
    An object with no detections is returned unchanged (covariance None, rms nan). A detection whose
    ellipsoid does not project (behind / around its camera) costs a large constant during the solve.
    See :class:`RefinementResult` for the outputs' conventions.
    """
    if len(initial) != len(observations):
        raise ValueError(f"{len(initial)} initial ellipsoids but {len(observations)} observation lists")
    if shape_prior_objects is not None and len(shape_prior_objects) != len(initial):
        raise ValueError(f"{len(initial)} initial ellipsoids but {len(shape_prior_objects)} shape_prior_objects flags")
    for obs in observations:
        for o in obs:
            if o.view not in cameras:
                raise ValueError(f"observation names view {o.view!r}, which is not in cameras")

    used_views = sorted({o.view for obs in observations for o in obs})
    cam_index = {v: j for j, v in enumerate(used_views)}
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()

    if refine_poses:
        rot_sigma, trans_sigma = (float(x) for x in pose_prior_sigmas)
        pose_noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([rot_sigma] * 3 + [trans_sigma] * 3))
        for v in used_views:
            key = _camera_key(cam_index[v])
            pose = _pose3(cameras[v].camera_to_world)
            values.insert(key, pose)
            graph.add(gtsam.PriorFactorPose3(key, pose, pose_noise))

    active = [i for i, obs in enumerate(observations) if obs]
    arrays = _CameraArrays.of(cameras, used_views)
    factors = _object_factors(active, observations, arrays, default_sigma_px, robust, robust_k,
                              cam_index if refine_poses else None)
    for i, factor in zip(active, factors):
        e = initial[i]
        t = np.eye(4)
        t[:3, :3], t[:3, 3] = e.rotation, e.center
        values.insert(_pose_key(i), _pose3(t))
        log_r = np.log(np.asarray(e.radii, float))
        values.insert(_radii_key(i), log_r)
        if shape_prior is not None and (shape_prior_objects is None or shape_prior_objects[i]):
            graph.add(shape_prior.factor(_radii_key(i)))
        elif log_radii_prior_sigma is not None and len(observations[i]) <= radii_prior_max_detections:
            graph.add(
                gtsam.PriorFactorVector(
                    _radii_key(i), log_r, gtsam.noiseModel.Isotropic.Sigma(3, float(log_radii_prior_sigma))
                )
            )
        graph.add(factor)

    if not active:
        return RefinementResult(
            ellipsoids=list(initial),
            covariances=[None] * len(initial),
            reprojection_rms_px=[math.nan] * len(initial),
            camera_to_world={v: np.array(c.camera_to_world) for v, c in cameras.items()},
            iterations=0,
            initial_error=0.0,
            final_error=0.0,
        )

    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(int(max_iterations))
    params.setRelativeErrorTol(relative_error_tol)
    params.setAbsoluteErrorTol(absolute_error_tol)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    initial_error = float(optimizer.error())  # the optimizer has evaluated the start already: no extra pass
    result = optimizer.optimize()
    final_error = float(optimizer.error())

    camera_to_world = {v: np.array(c.camera_to_world) for v, c in cameras.items()}
    refined_cameras = dict(cameras)
    if refine_poses:
        for v in used_views:
            m = result.atPose3(_camera_key(cam_index[v])).matrix()
            camera_to_world[v] = m
            c = cameras[v]
            refined_cameras[v] = Camera(c.K, c.width, c.height, m)

    refined_arrays = _CameraArrays.of(refined_cameras, used_views) if refine_poses else arrays
    ellipsoids = list(initial)
    rms = [math.nan] * len(initial)
    poses: dict[int, np.ndarray] = {}
    log_radii: dict[int, np.ndarray] = {}
    for i in active:
        pose = result.atPose3(_pose_key(i)).matrix()
        log_radii[i] = result.atVector(_radii_key(i))
        poses[i] = pose
        ellipsoids[i] = Ellipsoid(pose[:3, 3].copy(), np.exp(log_radii[i]), pose[:3, :3].copy())
    for i, value in zip(active, _reprojection_rms([poses[i] for i in active], [log_radii[i] for i in active],
                                                  [observations[i] for i in active], refined_arrays)):
        rms[i] = value

    covariances: list[np.ndarray | None] = [None] * len(initial)
    if compute_covariance:
        covariances = _covariances(graph, result, active, poses, observations, refine_poses, cam_index)

    return RefinementResult(
        ellipsoids=ellipsoids,
        covariances=covariances,
        reprojection_rms_px=rms,
        camera_to_world=camera_to_world,
        iterations=int(optimizer.iterations()),
        initial_error=initial_error,
        final_error=final_error,
    )


def _covariances(
    graph: gtsam.NonlinearFactorGraph,
    result: gtsam.Values,
    active: list[int],
    poses: dict[int, np.ndarray],
    observations: list[list[EllipseObservation]],
    refine_poses: bool,
    cam_index: dict[str, int],
) -> list[np.ndarray | None]:
    """Per-object 9x9 marginals; if the whole graph is indeterminate, each object is tried on its own."""
    n = len(observations)
    out: list[np.ndarray | None] = [None] * n
    try:
        marginals = gtsam.Marginals(graph, result)
    except RuntimeError:
        marginals = None
    if marginals is not None:
        for i in active:
            try:
                out[i] = _object_covariance(marginals, i, poses[i][:3, :3])
            except RuntimeError:
                out[i] = None
        return out
    # Fallback: the sub-graph of each object's own factors (and, with refine_poses, the priors of its
    # cameras), so one indeterminate object does not take every other covariance with it.
    mine = {_pose_key(i): i for i in active}
    mine.update({_radii_key(i): i for i in active})
    groups: dict[int, gtsam.NonlinearFactorGraph] = {i: gtsam.NonlinearFactorGraph() for i in active}
    camera_priors: dict[int, gtsam.NonlinearFactor] = {}
    for k in range(graph.size()):
        f = graph.at(k)
        keys = list(f.keys())
        owners = {mine[key] for key in keys if key in mine}
        if len(owners) == 1:
            groups[owners.pop()].add(f)
        elif not owners and len(keys) == 1:
            camera_priors[keys[0]] = f
    for i in active:
        sub = groups[i]
        if refine_poses:
            for view in {o.view for o in observations[i]}:
                sub.add(camera_priors[_camera_key(cam_index[view])])
        try:  # extra entries in `result` (other objects' variables) are ignored by Marginals
            out[i] = _object_covariance(gtsam.Marginals(sub, result), i, poses[i][:3, :3])
        except RuntimeError:
            out[i] = None
    return out
