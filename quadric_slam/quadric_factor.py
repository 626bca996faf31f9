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
from typing import Callable

import gtsam
import numpy as np

from .camera import Camera
from .ellipse import ellipse_shape_matrix, normalize_ellipses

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
_GEN_TOP = np.ascontiguousarray(POSE_GENERATORS[:, :3, :])  # (6, 3, 4)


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


def _readback(c: np.ndarray) -> tuple[float, np.ndarray, float, float, float] | None:
    """``(gamma, ctr, M00, M01, M11)`` of an unnormalised dual conic, or None if it is not a real ellipse."""
    gamma = c[2, 2]
    if not gamma < 0.0:
        return None
    ctr = c[:2, 2] / gamma
    m00 = -c[0, 0] / gamma + ctr[0] * ctr[0]
    m11 = -c[1, 1] / gamma + ctr[1] * ctr[1]
    m01 = -c[0, 1] / gamma + ctr[0] * ctr[1]
    det = m00 * m11 - m01 * m01
    if not (det > 0.0 and m00 > 0.0):
        return None
    return gamma, ctr, m00, m01, m11


def project_to_residual_space(
    ellipsoid_pose: np.ndarray,
    log_radii: np.ndarray,
    world_to_camera: np.ndarray,
    K: np.ndarray,
    *,
    jacobians: bool = False,
    camera_jacobian: bool = False,
) -> tuple[np.ndarray, np.ndarray | None] | None:
    """The projected ellipse as ``(cx, cy, S00, sqrt(2) S01, S11)`` (pixels) and its Jacobian.

    ``ellipsoid_pose`` is the 4x4 ``[[R, c], [0, 1]]``, ``world_to_camera`` 4x4, ``K`` 3x3. With
    ``jacobians`` the second item is ``(5, 9)`` over ``(xi_ellipsoid (6, GTSAM order), log_radii (3))``,
    or ``(5, 15)`` with ``camera_jacobian`` (then the camera's tangent ``eta`` (6) follows, for
    ``camera_to_world' = camera_to_world * Exp(eta)``). Returns None when the ellipsoid does not
    project to a real ellipse (partly behind the camera or around it).
    """
    a = world_to_camera @ ellipsoid_pose  # ellipsoid pose in the camera frame
    if a[2, 3] <= 0.0:  # centre behind the camera
        return None
    r2 = np.exp(2.0 * np.asarray(log_radii, float))
    b = K @ a[:3, :]  # 3x4, C* = B D B^T with D = diag(r^2, -1)
    bd = b * np.array([r2[0], r2[1], r2[2], -1.0])
    c = bd @ b.T
    rb = _readback(c)
    if rb is None:
        return None
    gamma, ctr, m00, m01, m11 = rb
    det = m00 * m11 - m01 * m01
    delta = math.sqrt(det)
    tau = math.sqrt(m00 + m11 + 2.0 * delta)
    s00, s01, s11 = (m00 + delta) / tau, m01 / tau, (m11 + delta) / tau
    value = np.array([ctr[0], ctr[1], s00, SQRT2 * s01, s11])
    if not jacobians:
        return value, None

    # dC* for every tangent direction, stacked (k, 3, 3).
    b3 = b[:, :3]
    db_pose = b @ POSE_GENERATORS  # (6, 3, 4): dB = B G_k
    x = db_pose @ bd.T
    dc_pose = x + np.swapaxes(x, 1, 2)
    dc_rad = (2.0 * r2)[:, None, None] * (b3.T[:, :, None] * b3.T[:, None, :])  # 2 r_i^2 b_i b_i^T
    parts = [dc_pose, dc_rad]
    if camera_jacobian:
        db_cam = -(K @ (_GEN_TOP @ a))  # dB = -K [I|0] G_k A
        x = db_cam @ bd.T
        parts.append(x + np.swapaxes(x, 1, 2))
    dc = np.concatenate(parts, axis=0)

    # Chain rule through the read-back (vectorised over the k directions).
    dg = dc[:, 2, 2]
    du0, du1 = dc[:, 0, 2], dc[:, 1, 2]
    dctr0 = (du0 - ctr[0] * dg) / gamma
    dctr1 = (du1 - ctr[1] * dg) / gamma
    g2 = gamma * gamma
    dm00 = -dc[:, 0, 0] / gamma + c[0, 0] * dg / g2 + 2.0 * ctr[0] * dctr0
    dm11 = -dc[:, 1, 1] / gamma + c[1, 1] * dg / g2 + 2.0 * ctr[1] * dctr1
    dm01 = -dc[:, 0, 1] / gamma + c[0, 1] * dg / g2 + dctr0 * ctr[1] + ctr[0] * dctr1
    ddelta = (m11 * dm00 + m00 * dm11 - 2.0 * m01 * dm01) / (2.0 * delta)
    dtau = (dm00 + dm11 + 2.0 * ddelta) / (2.0 * tau)
    ds00 = (dm00 + ddelta - s00 * dtau) / tau
    ds01 = (dm01 - s01 * dtau) / tau
    ds11 = (dm11 + ddelta - s11 * dtau) / tau
    jac = np.stack([dctr0, dctr1, ds00, SQRT2 * ds01, ds11])
    return value, jac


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
                jac[0] = j[:, :6]
                jac[1] = j[:, 6:9]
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
            jac[0] = j[:, :6]
            jac[1] = j[:, 6:9]
            jac[2] = j[:, 9:15]
        return value - meas

    return error_with_camera


def make_noise_model(sigmas: np.ndarray, robust: str = "huber", robust_k: float = 1.345) -> gtsam.noiseModel.Base:
    """Diagonal noise on the 5 residual entries, wrapped in a Huber/Cauchy kernel (``robust='none'``: plain)."""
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
