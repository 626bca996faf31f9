"""The ellipse-reprojection factor of a dual-quadric ellipsoid, with analytic Jacobians.

Variables (GTSAM, right-perturbation on Pose3: ``X' = X * Exp(xi)``, tangent ``xi = (omega, v)``,
rotation first, translation in the *body* frame):

- the ellipsoid's pose ``X = [[R, c], [0, 1]]`` (``gtsam.Pose3``: rotation R, columns are the
  axis directions; translation c, the centre, metres),
- its log-radii ``s`` (a 3-vector, ``radii = exp(s)``, so the radii stay positive),
- optionally the camera pose ``W`` (``camera_to_world``, ``gtsam.Pose3``).

Projection: ``Q* = X diag(r0^2, r1^2, r2^2, -1) X^T``, ``C* = P Q* P^T`` with ``P = K [I | 0] W^-1``
(DESIGN.md). The ellipse is read back from ``C*``: centre ``ctr = C*[:2, 2] / C*[2, 2]`` and shape
``M = -C*[:2, :2] / C*[2, 2] + ctr ctr^T`` (``M = R diag(a^2, b^2) R^T``).

Residual (5-vector, pixels), smooth everywhere (no jump at theta = +-pi/2, defined for circles)::

    r = [ctr - ctr_det,  S00 - S00_det,  sqrt(2) (S01 - S01_det),  S11 - S11_det]

with ``S = M^(1/2) = R diag(a, b) R^T`` the square-root shape matrix, computed in closed form
``S = (M + sqrt(det M) I) / sqrt(tr M + 2 sqrt(det M))``. The sqrt(2) on the off-diagonal entry makes
``|r[2:]|`` the Frobenius norm of ``S - S_det``, which does not depend on the image axes.

Whitening (``residual_sigmas``): the centre entries take the detection's ``s_cx, s_cy`` directly. A
perturbation ``(da, db, dtheta)`` moves ``S`` by ``[[da, (a-b) dtheta], [(a-b) dtheta, db]]`` in the
ellipse's own axes, whose squared Frobenius norm is ``da^2 + db^2 + 2 (a-b)^2 dtheta^2``; spread evenly
over the three shape entries, each gets the sigma ``sqrt((s_a^2 + s_b^2 + 2 (a-b)^2 s_theta^2) / 3)``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import gtsam
import numpy as np

from .camera import Camera
from .ellipse import normalize_ellipses
from .projection import ConicImage, dual_conic, image_parts

SQRT2 = math.sqrt(2.0)
# Residual returned when the ellipsoid is behind / around the camera during a trial step: large but
# finite, so Levenberg-Marquardt rejects the step instead of crashing (Jacobians are then zero).
INVALID_RESIDUAL_PX = 1.0e6


def _pose_generators() -> np.ndarray:
    """The six 4x4 generators ``G_k`` of se(3) in GTSAM tangent order ``(omega, v)``."""
    g = np.zeros((6, 4, 4))
    for k in range(3):
        w = np.zeros(3)
        w[k] = 1.0
        g[k, :3, :3] = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
        g[3 + k, k, 3] = 1.0
    return g


POSE_GENERATORS = _pose_generators()


def sqrt_shape_matrix(ellipses: np.ndarray) -> np.ndarray:
    """``S = R diag(a, b) R^T`` (..., 2, 2), pixels: the square root of the ellipse's shape matrix."""
    e = np.asarray(ellipses, float)
    c, s = np.cos(e[..., 4]), np.sin(e[..., 4])
    a, b = e[..., 2], e[..., 3]
    out = np.empty(e.shape[:-1] + (2, 2))
    out[..., 0, 0] = a * c * c + b * s * s
    out[..., 1, 1] = a * s * s + b * c * c
    out[..., 0, 1] = out[..., 1, 0] = (a - b) * c * s
    return out


def measurement_vector(ellipse: np.ndarray) -> np.ndarray:
    """The detection in residual space: ``(cx, cy, S00, sqrt(2) S01, S11)`` (pixels)."""
    e = normalize_ellipses(np.asarray(ellipse, float).reshape(5))
    s = sqrt_shape_matrix(e)
    return np.array([e[0], e[1], s[0, 0], SQRT2 * s[0, 1], s[1, 1]])


def residual_sigmas(ellipse: np.ndarray, sigma: np.ndarray | None, default_sigma_px: float = 1.0) -> np.ndarray:
    """Per-entry 1-sigma (5,) in residual space (pixels) from the detection's ``(s_cx, s_cy, s_a, s_b, s_theta)``.

    ``None`` gives ``default_sigma_px`` on every entry. See the module docstring for the mapping.
    """
    if sigma is None:
        return np.full(5, float(default_sigma_px))
    sg = np.asarray(sigma, float).reshape(5)
    if not np.all(np.isfinite(sg)) or np.any(sg[:4] <= 0) or sg[4] < 0:
        raise ValueError(f"detection sigma must be finite with positive (cx, cy, a, b) entries, got {sg}")
    e = normalize_ellipses(np.asarray(ellipse, float).reshape(5))
    shape = math.sqrt((sg[2] ** 2 + sg[3] ** 2 + 2.0 * (e[2] - e[3]) ** 2 * sg[4] ** 2) / 3.0)
    return np.array([sg[0], sg[1], shape, shape, shape])


def measurement_vectors(ellipses: np.ndarray) -> np.ndarray:
    """Detections ``(N, 5)`` in residual space: ``(cx, cy, S00, sqrt(2) S01, S11)`` (N, 5), pixels."""
    e = normalize_ellipses(np.asarray(ellipses, float).reshape(-1, 5))
    s = sqrt_shape_matrix(e)
    return np.stack([e[:, 0], e[:, 1], s[:, 0, 0], SQRT2 * s[:, 0, 1], s[:, 1, 1]], axis=1)


def residual_readback(image: ConicImage, with_map: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """The ellipses of dual conics in residual space, and the linear maps from ``dvech(C*)``; batched (N,).

    ``image`` comes from :func:`quadric_slam.projection.image_parts` (the validity rule; ``C*`` at the scale of
    ``Q*[3,3] = -1``). Returns ``y`` (N, 5) ``= (cx, cy, S00, sqrt(2) S01, S11)`` and ``L`` (N, 5, 6) with
    ``dy = L dvech(C*)``, ``vech(C*) = (C00, C01, C02, C11, C12, C22)`` (None without ``with_map``). Rows where
    ``image.valid`` is False hold finite values of no meaning.
    """
    c = image.dual_conic.reshape(-1, 3, 3)
    valid = image.valid.reshape(-1)
    x0, x1 = image.center.reshape(-1, 2).T
    m = image.shape.reshape(-1, 2, 2)
    m00, m01, m11 = m[:, 0, 0], m[:, 0, 1], m[:, 1, 1]
    delta = np.sqrt(m00 * m11 - m01 * m01)
    tau = np.sqrt(m00 + m11 + 2.0 * delta)
    s00, s01, s11 = (m00 + delta) / tau, m01 / tau, (m11 + delta) / tau
    y = np.stack([x0, x1, s00, SQRT2 * s01, s11], axis=1)
    if not with_map:
        return y, None
    n = len(c)
    g = np.where(valid, c[:, 2, 2], -1.0)
    ig, ig2 = 1.0 / g, 1.0 / (g * g)
    jx0, jx1 = np.zeros((n, 6)), np.zeros((n, 6))  # d(centre)/dvech: dx = (dC_:2,2 - x dC22) / g
    jx0[:, 2], jx0[:, 5] = ig, -x0 * ig
    jx1[:, 4], jx1[:, 5] = ig, -x1 * ig
    jm = np.empty((n, 3, 6))  # rows M00, M01, M11: dM = -dN/g + N dg/g^2 + dx x^T + x dx^T
    jm[:, 0] = 2.0 * x0[:, None] * jx0
    jm[:, 1] = x1[:, None] * jx0 + x0[:, None] * jx1
    jm[:, 2] = 2.0 * x1[:, None] * jx1
    jm[:, 0, 0] -= ig
    jm[:, 1, 1] -= ig
    jm[:, 2, 3] -= ig
    jm[:, 0, 5] += c[:, 0, 0] * ig2
    jm[:, 1, 5] += c[:, 0, 1] * ig2
    jm[:, 2, 5] += c[:, 1, 1] * ig2
    # S = (M + delta I) / tau: d delta = (m11 dM00 + m00 dM11 - 2 m01 dM01) / (2 delta),
    # d tau = (dM00 + dM11 + 2 d delta) / (2 tau), dS = (dM + d delta I - S d tau) / tau.
    gd = np.stack([m11 / (2.0 * delta), -m01 / delta, m00 / (2.0 * delta)], axis=1)  # d delta / d(M00, M01, M11)
    gt = (2.0 * gd + np.array([1.0, 0.0, 1.0])) / (2.0 * tau[:, None])  # d tau / d(M00, M01, M11)
    s = np.stack([s00, s01, s11], axis=1)
    jsm = (np.eye(3)[None] + gd[:, None, :] * np.array([1.0, 0.0, 1.0])[None, :, None] - s[:, :, None] * gt[:, None, :])
    jsm = jsm / tau[:, None, None] * np.array([1.0, SQRT2, 1.0])[None, :, None]
    lmap = np.empty((n, 5, 6))
    lmap[:, 0], lmap[:, 1] = jx0, jx1
    lmap[:, 2:] = jsm @ jm
    return y, lmap


# vech(C*) index pairs (C00, C01, C02, C11, C12, C22)
_VI = np.array([0, 0, 0, 1, 1, 2])
_VJ = np.array([0, 1, 2, 1, 2, 2])
_DIAG = np.arange(4)
_GEN_FLAT = np.ascontiguousarray(POSE_GENERATORS.transpose(1, 0, 2).reshape(4, 24))  # [p, (k, q)] = G_k[p, q]
_GEN_TOP_ROWS = np.ascontiguousarray(POSE_GENERATORS[:, :3, :].transpose(1, 0, 2).reshape(18, 4))  # [(m, k), q]


@dataclass
class ViewProjections:
    """One ellipsoid projected into N cameras (:func:`project_views`).

    ``values`` (N, 5): the ellipses in residual space (pixels); ``valid`` (N,): the validity rule
    (:mod:`quadric_slam.projection`; invalid rows hold values of no meaning). With Jacobians:
    ``j_pose`` (N, 5, 6), ``j_log_radii`` (N, 5, 3) and, for variable cameras, ``j_camera`` (N, 5, 6).
    """

    values: np.ndarray
    valid: np.ndarray
    j_pose: np.ndarray | None = None
    j_log_radii: np.ndarray | None = None
    j_camera: np.ndarray | None = None


def _vech_sym(x: np.ndarray) -> np.ndarray:
    """``vech(X_k + X_k^T)`` (N, 6, K) of matrices ``x[n, i, k, j] = X_k[i, j]`` (N, 3, K, 3)."""
    return x[:, _VI, :, _VJ].transpose(1, 0, 2) + x[:, _VJ, :, _VI].transpose(1, 0, 2)


def project_views(
    ellipsoid_pose: np.ndarray,
    log_radii: np.ndarray,
    world_to_camera: np.ndarray,
    K: np.ndarray,
    *,
    jacobians: bool = False,
    camera_jacobian: bool = False,
) -> ViewProjections:
    """Ellipsoid images in N cameras, in residual space, with analytic Jacobians; vectorised over the N rows.

    ``ellipsoid_pose`` is the 4x4 ``[[R, c], [0, 1]]`` (or one per row, (N, 4, 4)), ``log_radii`` (3,) (or
    (N, 3)), ``world_to_camera`` (N, 4, 4), ``K`` (N, 3, 3). The projection is
    :func:`quadric_slam.projection.dual_conic` in the ellipsoid's own frame: ``C* = B D B^T`` with
    ``B = K [I|0] W^-1 X`` (the camera ``P X``, 3x4) and ``D = diag(r^2, -1)`` (= ``P Q* P^T``). Jacobians
    (GTSAM tangent order ``(omega, v)``, right perturbations): ``dC* = dB D B^T + B D dB^T + B dD B^T`` with
    ``dB = B G_k`` for the ellipsoid, ``dB = -K [I|0] G_k W^-1 X`` for the camera
    (``camera_to_world' = camera_to_world * Exp(eta)``), ``dD = 2 r_i^2 e_i e_i^T`` for ``s_i``; then
    ``dy = L dvech(C*)`` (:func:`residual_readback`).
    """
    w2c = np.asarray(world_to_camera, float).reshape(-1, 4, 4)
    k_mat = np.asarray(K, float).reshape(-1, 3, 3)
    n = len(w2c)
    a = w2c @ np.asarray(ellipsoid_pose, float)  # (N, 4, 4): the ellipsoid pose in each camera frame
    r2 = np.broadcast_to(np.exp(2.0 * np.asarray(log_radii, float)), (n, 3))
    d = np.concatenate([r2, np.full((n, 1), -1.0)], axis=1)  # (N, 4): D = diag(r^2, -1)
    d_mat = np.zeros((n, 4, 4))
    d_mat[:, _DIAG, _DIAG] = d
    b = k_mat @ a[:, :3, :]  # (N, 3, 4)
    image = image_parts(*dual_conic(b, d_mat))
    value, lmap = residual_readback(image, jacobians)
    out = ViewProjections(value, image.valid)
    if not jacobians:
        return out
    bd_t = np.swapaxes(b * d[:, None, :], 1, 2)  # (B D)^T
    x = ((b @ _GEN_FLAT).reshape(n, 18, 4) @ bd_t).reshape(n, 3, 6, 3)  # X_k = B G_k D B^T
    out.j_pose = lmap @ _vech_sym(x)
    b3 = b[:, :, :3]
    out.j_log_radii = lmap @ ((2.0 * r2)[:, None, :] * b3[:, _VI] * b3[:, _VJ])
    if camera_jacobian:
        # [(i, k), q] = (K [I|0] G_k A)[i, q]
        db_cam = (k_mat @ (_GEN_TOP_ROWS @ a).reshape(n, 3, 24)).reshape(n, 18, 4)
        x = (db_cam @ bd_t).reshape(n, 3, 6, 3)
        out.j_camera = -(lmap @ _vech_sym(x))
    return out


def project_to_residual_space(
    ellipsoid_pose: np.ndarray,
    log_radii: np.ndarray,
    world_to_camera: np.ndarray,
    K: np.ndarray,
    *,
    jacobians: bool = False,
    camera_jacobian: bool = False,
) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None] | None:
    """The projected ellipse in one camera as ``(cx, cy, S00, sqrt(2) S01, S11)`` (pixels) and its Jacobians.

    :func:`project_views` for one camera (``world_to_camera`` 4x4, ``K`` 3x3). With ``jacobians`` the second
    item is ``(J_pose (5, 6), J_log_radii (5, 3))``, plus ``J_camera (5, 6)`` with ``camera_jacobian``.
    Returns None when the ellipsoid does not project (the validity rule of :mod:`quadric_slam.projection`).
    """
    out = project_views(ellipsoid_pose, log_radii, world_to_camera, K, jacobians=jacobians,
                        camera_jacobian=camera_jacobian)
    if not out.valid[0]:
        return None
    if not jacobians:
        return out.values[0], None
    jac = (out.j_pose[0], out.j_log_radii[0]) + ((out.j_camera[0],) if camera_jacobian else ())
    return out.values[0], jac


def ellipse_residual(
    ellipsoid_pose: np.ndarray, log_radii: np.ndarray, camera: Camera, measured_ellipse: np.ndarray
) -> np.ndarray | None:
    """The unwhitened 5-vector residual (pixels) of one detection, or None if it does not project."""
    out = project_to_residual_space(ellipsoid_pose, log_radii, camera.world_to_camera, camera.K)
    if out is None:
        return None
    return out[0] - measurement_vector(measured_ellipse)


def _invalid(jac: list | None, widths: tuple[int, ...]) -> np.ndarray:
    if jac is not None:
        for i, w in enumerate(widths):
            jac[i] = np.zeros((5, w))
    return np.full(5, INVALID_RESIDUAL_PX)


def make_error_function(
    camera: Camera, measured_ellipse: np.ndarray, *, camera_pose_variable: bool = False
) -> Callable[[gtsam.CustomFactor, gtsam.Values, list | None], np.ndarray]:
    """The ``error_func(this, values, jacobians)`` of a ``gtsam.CustomFactor``.

    Keys: ``(ellipsoid Pose3, log-radii Vector3)`` and, with ``camera_pose_variable``, the camera's
    ``camera_to_world`` Pose3 third; otherwise the camera pose is a constant of the factor.
    """
    meas = measurement_vector(measured_ellipse)
    k_mat = np.array(camera.K, float)
    w2c_fixed = camera.world_to_camera

    if not camera_pose_variable:

        def error_fixed(this: gtsam.CustomFactor, values: gtsam.Values, jac: list | None) -> np.ndarray:
            keys = this.keys()
            pose = values.atPose3(keys[0]).matrix()
            s = values.atVector(keys[1])
            out = project_to_residual_space(pose, s, w2c_fixed, k_mat, jacobians=jac is not None)
            if out is None:
                return _invalid(jac, (6, 3))
            value, j = out
            if jac is not None:
                jac[0], jac[1] = j
            return value - meas

        return error_fixed

    def error_with_camera(this: gtsam.CustomFactor, values: gtsam.Values, jac: list | None) -> np.ndarray:
        keys = this.keys()
        pose = values.atPose3(keys[0]).matrix()
        s = values.atVector(keys[1])
        w2c = values.atPose3(keys[2]).inverse().matrix()
        out = project_to_residual_space(
            pose, s, w2c, k_mat, jacobians=jac is not None, camera_jacobian=jac is not None
        )
        if out is None:
            return _invalid(jac, (6, 3, 6))
        value, j = out
        if jac is not None:
            jac[0], jac[1], jac[2] = j
        return value - meas

    return error_with_camera


def make_noise_model(sigmas: np.ndarray, robust: str = "huber", robust_k: float = 1.345) -> gtsam.noiseModel.Base:
    """Diagonal noise on the 5 residual entries, wrapped in a Huber/Cauchy kernel (``robust="none"``: plain).

    GTSAM applies the kernel to the norm of the whole whitened 5-vector, so a bad detection is
    down-weighted as one; ``robust_k`` is in whitened units (sigmas).
    """
    base = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, float))
    kind = robust.lower()
    if kind == "none":
        return base
    if kind == "huber":
        kernel = gtsam.noiseModel.mEstimator.Huber.Create(float(robust_k))
    elif kind == "cauchy":
        kernel = gtsam.noiseModel.mEstimator.Cauchy.Create(float(robust_k))
    else:
        raise ValueError(f"robust must be 'huber', 'cauchy' or 'none', got {robust!r}")
    return gtsam.noiseModel.Robust.Create(kernel, base)


def make_quadric_factor(
    ellipsoid_pose_key: int,
    log_radii_key: int,
    camera: Camera,
    measured_ellipse: np.ndarray,
    noise_model: gtsam.noiseModel.Base,
    *,
    camera_pose_key: int | None = None,
) -> gtsam.CustomFactor:
    """A ``gtsam.CustomFactor`` comparing the projected ellipse of one ellipsoid with one detection.

    With ``camera_pose_key`` the camera's ``camera_to_world`` is a variable (its value in the graph
    replaces ``camera.camera_to_world``); otherwise the camera pose is fixed.
    """
    keys = [ellipsoid_pose_key, log_radii_key] + ([camera_pose_key] if camera_pose_key is not None else [])
    func = make_error_function(camera, measured_ellipse, camera_pose_variable=camera_pose_key is not None)
    return gtsam.CustomFactor(noise_model, gtsam.KeyVector(keys), func)


# ----------------------------------------------------------------------------- one factor per object


def robust_weights(norms: np.ndarray, robust: str = "huber", robust_k: float = 1.345) -> tuple[np.ndarray, np.ndarray]:
    """GTSAM's M-estimators on whitened block norms ``e`` (N,): ``(sqrt(weight(e)), rho(e))``.

    The same functions as ``gtsam.noiseModel.mEstimator`` (``robust`` as in :func:`make_noise_model`):
    Huber ``w = min(1, k / e)``, ``rho = e^2 / 2`` (``e <= k``) else ``k (e - k / 2)``; Cauchy
    ``w = k^2 / (k^2 + e^2)``, ``rho = k^2 / 2 log(1 + e^2 / k^2)``; ``"none"``: ``w = 1``, ``rho = e^2 / 2``.
    """
    e = np.abs(np.asarray(norms, float))
    kind = robust.lower()
    k = float(robust_k)
    if kind == "none":
        return np.ones_like(e), 0.5 * e * e
    if kind == "huber":
        inner = e <= k
        return (np.sqrt(np.where(inner, 1.0, k / np.where(inner, 1.0, e))),
                np.where(inner, 0.5 * e * e, k * (e - 0.5 * k)))
    if kind == "cauchy":
        return np.sqrt(k * k / (k * k + e * e)), 0.5 * k * k * np.log1p(e * e / (k * k))
    raise ValueError(f"robust must be 'huber', 'cauchy' or 'none', got {robust!r}")


@dataclass
class ObjectObservations:
    """The detections of one object, as the object factor holds them (N detections).

    ``world_to_camera`` (N, 4, 4) and ``K`` (N, 3, 3): the cameras (fixed poses); ``measured`` (N, 5): the
    detections in residual space (:func:`measurement_vectors`); ``sigmas`` (N, 5): their 1-sigma in residual
    space (:func:`residual_sigmas`), pixels.
    """

    world_to_camera: np.ndarray
    K: np.ndarray
    measured: np.ndarray
    sigmas: np.ndarray

    @classmethod
    def of(cls, cameras: list[Camera], ellipses: np.ndarray, sigmas: np.ndarray) -> "ObjectObservations":
        return cls(np.stack([c.world_to_camera for c in cameras]), np.stack([np.asarray(c.K, float) for c in cameras]),
                   measurement_vectors(ellipses), np.asarray(sigmas, float).reshape(-1, 5))

    def __len__(self) -> int:
        return len(self.measured)


def object_residuals(obs: ObjectObservations, pose: np.ndarray, log_radii: np.ndarray, *, jacobians: bool = False,
                     world_to_camera: np.ndarray | None = None, camera_jacobian: bool = False):
    """Whitened residuals ``(N, 5)`` of one object's detections and, with ``jacobians``, their whitened Jacobians.

    ``world_to_camera`` (N, 4, 4) replaces the observations' own camera poses (variable cameras). Where the
    ellipsoid does not project, the unwhitened residual is ``INVALID_RESIDUAL_PX`` on every entry and the
    Jacobians are zero (as in the single-detection factor). Returns ``(r_w, J_pose_w, J_log_radii_w,
    J_camera_w)``; the Jacobians are None without ``jacobians`` (``J_camera_w`` without ``camera_jacobian``).
    """
    w2c = obs.world_to_camera if world_to_camera is None else world_to_camera
    proj = project_views(pose, log_radii, w2c, obs.K, jacobians=jacobians, camera_jacobian=camera_jacobian)
    ok = proj.valid[:, None]
    r = np.where(ok, proj.values - obs.measured, INVALID_RESIDUAL_PX) / obs.sigmas
    if not jacobians:
        return r, None, None, None
    scale = np.where(ok, 1.0 / obs.sigmas, 0.0)[:, :, None]
    j_cam = proj.j_camera * scale if camera_jacobian else None
    return r, proj.j_pose * scale, proj.j_log_radii * scale, j_cam


def _robust_rows(r: np.ndarray, robust: str, robust_k: float) -> tuple[np.ndarray, np.ndarray]:
    """Per detection (N,): ``sqrt(w(|r_n|))`` (scales the linearised block) and ``sqrt(2 rho(|r_n|)) / |r_n|``
    (scales the residual whose ``0.5 |.|^2`` is GTSAM's robust error) of whitened residuals ``r`` (N, 5)."""
    norms = np.sqrt(np.sum(r * r, axis=1))
    sqrt_w, rho = robust_weights(norms, robust, robust_k)
    pos = norms > 0
    return sqrt_w, np.where(pos, np.sqrt(2.0 * rho) / np.where(pos, norms, 1.0), 1.0)


def make_object_factor(
    ellipsoid_pose_key: int,
    log_radii_key: int,
    obs: ObjectObservations,
    robust: str = "huber",
    robust_k: float = 1.345,
    *,
    camera_pose_keys: list[int] | None = None,
) -> gtsam.CustomFactor:
    """One ``gtsam.CustomFactor`` holding all N detections of one object (5N stacked residuals).

    It is the sum of N single-detection factors (:func:`make_quadric_factor` with
    ``make_noise_model(sigmas, robust, robust_k)``), evaluated in one vectorised call: the same error and the
    same linearised system, so Levenberg-Marquardt takes the same steps. GTSAM's robust noise model acts on
    each detection's whitened 5-vector ``r_n`` alone, so the factor whitens and reweights itself and carries a
    unit noise model: linearising (Jacobians asked for), it returns ``sqrt(w(|r_n|)) r_n`` and
    ``sqrt(w(|r_n|)) J_n`` (GTSAM's iteratively reweighted block); evaluating the error alone, it returns
    ``r_n sqrt(2 rho(|r_n|)) / |r_n|``, whose ``0.5 |.|^2`` is the robust loss ``rho`` GTSAM would report
    (:func:`robust_weights`).

    Keys: ``(ellipsoid Pose3, log-radii Vector3)``, then with ``camera_pose_keys`` (one per detection, the
    camera's ``camera_to_world`` Pose3) each distinct camera key once, in order of first appearance; the
    observations' own camera poses are then replaced by the values of those keys.
    """
    robust_weights(np.zeros(1), robust, robust_k)  # validate the kernel name now, not inside the solve
    n = len(obs)
    cam_keys = list(dict.fromkeys(camera_pose_keys)) if camera_pose_keys is not None else []
    if camera_pose_keys is not None and len(camera_pose_keys) != n:
        raise ValueError(f"{n} detections but {len(camera_pose_keys)} camera pose keys")
    slot = np.array([cam_keys.index(k) for k in camera_pose_keys], np.int64) if camera_pose_keys is not None else None

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jac: list | None) -> np.ndarray:
        pose = values.atPose3(ellipsoid_pose_key).matrix()
        s = values.atVector(log_radii_key)
        w2c = None
        if cam_keys:
            w2c = np.stack([values.atPose3(k).inverse().matrix() for k in cam_keys])[slot]
        r, j_pose, j_rad, j_cam = object_residuals(obs, pose, s, jacobians=jac is not None, world_to_camera=w2c,
                                                   camera_jacobian=jac is not None and bool(cam_keys))
        sqrt_w, error_scale = _robust_rows(r, robust, robust_k)
        if jac is None:
            return (r * error_scale[:, None]).reshape(-1)
        jac[0] = (j_pose * sqrt_w[:, None, None]).reshape(5 * n, 6)
        jac[1] = (j_rad * sqrt_w[:, None, None]).reshape(5 * n, 3)
        for u in range(len(cam_keys)):
            block = np.where((slot == u)[:, None, None], j_cam * sqrt_w[:, None, None], 0.0)
            jac[2 + u] = block.reshape(5 * n, 6)
        return (r * sqrt_w[:, None]).reshape(-1)

    keys = gtsam.KeyVector([ellipsoid_pose_key, log_radii_key, *cam_keys])
    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(5 * n), keys, error)


class ObjectFactorBatch:
    """The object factors (:func:`make_object_factor`, fixed cameras) of many objects, evaluated together.

    GTSAM calls each factor on its own, but evaluates them all at the same ``Values`` in one pass (one
    linearisation, or one error evaluation). The first factor called in a pass evaluates every object of the
    batch in one vectorised call over all their detections; the others find their result cached. A cached
    result is used only when the object's own pose and log-radii equal (exactly) those it was computed for, so
    every factor returns exactly what its own :func:`make_object_factor` would (its residual depends only on
    those two variables). Every object's variables must be in the ``Values`` the factors are evaluated at.
    """

    def __init__(self, keys: list[tuple[int, int]], observations: list[ObjectObservations], robust: str = "huber",
                 robust_k: float = 1.345):
        robust_weights(np.zeros(1), robust, robust_k)  # validate the kernel name now, not inside the solve
        if len(keys) != len(observations):
            raise ValueError(f"{len(keys)} key pairs but {len(observations)} observation sets")
        self.keys = keys
        self.robust, self.robust_k = robust, robust_k
        self.sizes = [len(o) for o in observations]
        self.bounds = np.cumsum(self.sizes)[:-1]
        self.owner = np.repeat(np.arange(len(observations)), self.sizes)
        self.all = ObjectObservations(*(np.concatenate([getattr(o, f) for o in observations])
                                        for f in ("world_to_camera", "K", "measured", "sigmas")))
        self._poses = self._log_radii = None
        self._with_jacobians = False
        self._out: list = []

    def _evaluate(self, values: gtsam.Values, jacobians: bool) -> None:
        """Every object's factor output at ``values`` (one vectorised pass), cached per object."""
        self._poses = np.stack([values.atPose3(pk).matrix() for pk, _ in self.keys])
        self._log_radii = np.stack([values.atVector(rk) for _, rk in self.keys])
        r, j_pose, j_rad, _ = object_residuals(self.all, self._poses[self.owner], self._log_radii[self.owner],
                                               jacobians=jacobians)
        sqrt_w, error_scale = _robust_rows(r, self.robust, self.robust_k)
        err = np.split((r * error_scale[:, None]).reshape(-1, 5), self.bounds)
        if jacobians:
            lin = np.split(r * sqrt_w[:, None], self.bounds)
            jp = np.split(j_pose * sqrt_w[:, None, None], self.bounds)
            jr = np.split(j_rad * sqrt_w[:, None, None], self.bounds)
            self._out = list(zip(err, lin, jp, jr))
        else:
            self._out = [(e, None, None, None) for e in err]
        self._with_jacobians = jacobians

    def _cached(self, i: int, pose: np.ndarray, s: np.ndarray, jacobians: bool) -> bool:
        return (self._poses is not None and (self._with_jacobians or not jacobians)
                and np.array_equal(self._poses[i], pose) and np.array_equal(self._log_radii[i], s))

    def _error_function(self, i: int) -> Callable[[gtsam.CustomFactor, gtsam.Values, list | None], np.ndarray]:
        pose_key, radii_key = self.keys[i]
        n = self.sizes[i]

        def error(this: gtsam.CustomFactor, values: gtsam.Values, jac: list | None) -> np.ndarray:
            pose, s = values.atPose3(pose_key).matrix(), values.atVector(radii_key)
            if not self._cached(i, pose, s, jac is not None):
                self._evaluate(values, jac is not None)
            err, lin, jp, jr = self._out[i]
            if jac is None:
                return err.reshape(-1)
            jac[0], jac[1] = jp.reshape(5 * n, 6), jr.reshape(5 * n, 3)
            return lin.reshape(-1)

        return error

    def factors(self) -> list[gtsam.CustomFactor]:
        """One ``gtsam.CustomFactor`` per object (keys: its pose, its log-radii), in the order of ``keys``."""
        return [gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(5 * n), gtsam.KeyVector(list(k)),
                                   self._error_function(i))
                for i, (k, n) in enumerate(zip(self.keys, self.sizes))]
