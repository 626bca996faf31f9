"""The scalar (one camera at a time, plain floats) projection of the ellipse factor before it was vectorised.

Kept as the reference the vectorised :func:`quadric_slam.quadric_factor.project_views` must agree with.
"""
from __future__ import annotations

import math

import numpy as np

from quadric_slam.quadric_factor import POSE_GENERATORS, SQRT2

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
