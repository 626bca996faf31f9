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
from .ellipse import normalize_ellipses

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


def readback_jacobian(c: np.ndarray, with_map: bool = True) -> tuple[np.ndarray, np.ndarray | None] | None:
    """The ellipse of an unnormalised dual conic in residual space, and its linear map from ``dvech(C*)``.

    Returns ``(y, L)``: ``y = (cx, cy, S00, sqrt(2) S01, S11)`` (5,) and ``L`` (5, 6) with
    ``dy = L dvech(C*)``, ``vech(C*) = (C00, C01, C02, C11, C12, C22)``; or None when ``C*`` is not the
    dual of a real ellipse seen from in front (``C*[2,2] < 0`` after ``C* = P Q* P^T`` with ``Q*[3,3] = -1``).
    ``L`` is None when ``with_map`` is False.
    """
    (c00, c01, c02), (_, c11, c12), (_, _, g) = c.tolist()
    if not g < 0.0:
        return None
    x0, x1 = c02 / g, c12 / g  # ellipse centre
    m00 = -c00 / g + x0 * x0
    m11 = -c11 / g + x1 * x1
    m01 = -c01 / g + x0 * x1
    det = m00 * m11 - m01 * m01
    if not (det > 0.0 and m00 > 0.0):
        return None
    delta = math.sqrt(det)
    tau = math.sqrt(m00 + m11 + 2.0 * delta)
    s00, s01, s11 = (m00 + delta) / tau, m01 / tau, (m11 + delta) / tau
    y = np.array([x0, x1, s00, SQRT2 * s01, s11])
    if not with_map:
        return y, None
    ig, ig2 = 1.0 / g, 1.0 / (g * g)
    # d(centre)/dvech: dx = (dC_:2,2 - x dC22) / g
    jx0 = (0.0, 0.0, ig, 0.0, 0.0, -x0 * ig)
    jx1 = (0.0, 0.0, 0.0, 0.0, ig, -x1 * ig)
    # dM = -dN/g + N dg/g^2 + dx x^T + x dx^T  (rows M00, M01, M11)
    jm00 = [2.0 * x0 * v for v in jx0]
    jm00[0] -= ig
    jm00[5] += c00 * ig2
    jm11 = [2.0 * x1 * v for v in jx1]
    jm11[3] -= ig
    jm11[5] += c11 * ig2
    jm01 = [x1 * u + x0 * v for u, v in zip(jx0, jx1)]
    jm01[1] -= ig
    jm01[5] += c01 * ig2
    # S = (M + delta I) / tau: d delta = (m11 dM00 + m00 dM11 - 2 m01 dM01) / (2 delta),
    # d tau = (dM00 + dM11 + 2 d delta) / (2 tau), dS = (dM + d delta I - S d tau) / tau.
    gd00, gd01, gd11 = m11 / (2.0 * delta), -m01 / delta, m00 / (2.0 * delta)
    it, it2 = 1.0 / tau, 1.0 / (2.0 * tau)
    gt00, gt01, gt11 = (1.0 + 2.0 * gd00) * it2, 2.0 * gd01 * it2, (1.0 + 2.0 * gd11) * it2
    jsm = (
        ((1.0 + gd00 - s00 * gt00) * it, (gd01 - s00 * gt01) * it, (gd11 - s00 * gt11) * it),
        (SQRT2 * -s01 * gt00 * it, SQRT2 * (1.0 - s01 * gt01) * it, SQRT2 * -s01 * gt11 * it),
        ((gd00 - s11 * gt00) * it, (gd01 - s11 * gt01) * it, (1.0 + gd11 - s11 * gt11) * it),
    )
    jm = (jm00, jm01, jm11)
    # plain-float 3x3 @ 3x6 (cheaper than building two small arrays for one matmul)
    rows = [jx0, jx1] + [[r[0] * jm[0][k] + r[1] * jm[1][k] + r[2] * jm[2][k] for k in range(6)] for r in jsm]
    lmap = np.array(rows)
    return y, lmap


# vech(C*) index pairs (C00, C01, C02, C11, C12, C22)
_VI = np.array([0, 0, 0, 1, 1, 2])
_VJ = np.array([0, 1, 2, 1, 2, 2])
_GEN_FLAT = np.ascontiguousarray(POSE_GENERATORS.transpose(1, 0, 2).reshape(4, 24))  # [p, (k, q)] = G_k[p, q]
_GEN_TOP_ROWS = np.ascontiguousarray(POSE_GENERATORS[:, :3, :].transpose(1, 0, 2).reshape(18, 4))  # [(m, k), q]


def project_to_residual_space(
    ellipsoid_pose: np.ndarray,
    log_radii: np.ndarray,
    world_to_camera: np.ndarray,
    K: np.ndarray,
    *,
    jacobians: bool = False,
    camera_jacobian: bool = False,
) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None] | None:
    """The projected ellipse as ``(cx, cy, S00, sqrt(2) S01, S11)`` (pixels) and its Jacobians.

    ``ellipsoid_pose`` is the 4x4 ``[[R, c], [0, 1]]``, ``world_to_camera`` 4x4, ``K`` 3x3. With
    ``jacobians`` the second item is ``(J_pose (5, 6), J_log_radii (5, 3))`` (pose tangent in GTSAM order),
    plus ``J_camera (5, 6)`` with ``camera_jacobian`` (for ``camera_to_world' = camera_to_world * Exp(eta)``).
    Returns None when the ellipsoid does not project to a real ellipse (partly behind the camera or
    around it).

    Chain rule: ``dC* = dB D B^T + B D dB^T + B dD B^T`` with ``B = K [I|0] W^-1 X`` (3x4),
    ``D = diag(r^2, -1)``; ``dB = B G_k`` for the ellipsoid, ``dB = -K [I|0] G_k W^-1 X`` for the camera,
    ``dD = 2 r_i^2 e_i e_i^T`` for ``s_i``; then ``dy = L dvech(C*)`` (:func:`readback_jacobian`).
    """
    a = world_to_camera @ ellipsoid_pose  # ellipsoid pose in the camera frame
    if a[2, 3] <= 0.0:  # centre behind the camera
        return None
    r2 = np.exp(2.0 * np.asarray(log_radii, float))
    b = K @ a[:3, :]  # 3x4, C* = B D B^T with D = diag(r^2, -1)
    bd = b * np.array([r2[0], r2[1], r2[2], -1.0])
    rb = readback_jacobian(bd @ b.T, jacobians)
    if rb is None:
        return None
    value, lmap = rb
    if not jacobians:
        return value, None
    # Ellipsoid pose: X[i, k, j] = (B G_k D B^T)[i, j]; dvech = X[i, k, j] + X[j, k, i].
    x = ((b @ _GEN_FLAT).reshape(18, 4) @ bd.T).reshape(3, 6, 3)
    j_pose = lmap @ (x[_VI, :, _VJ] + x[_VJ, :, _VI])
    b3 = b[:, :3]
    j_rad = lmap @ ((2.0 * r2) * b3[_VI] * b3[_VJ])
    if not camera_jacobian:
        return value, (j_pose, j_rad)
    db_cam = (K @ (_GEN_TOP_ROWS @ a).reshape(3, 24)).reshape(18, 4)  # [(i, k), q] = (K [I|0] G_k A)[i, q]
    x = (db_cam @ bd.T).reshape(3, 6, 3)
    j_cam = lmap @ -(x[_VI, :, _VJ] + x[_VJ, :, _VI])
    return value, (j_pose, j_rad, j_cam)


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
