"""Pinhole cameras in OpenCV axes (x right, y down, z forward).

A pose is ``camera_to_world`` (4x4, metres). ``P = K [R | t]`` where ``[R | t]``
is the world-to-camera transform (the inverse of ``camera_to_world``).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# OpenGL / nerfstudio cameras look down -z with y up; OpenCV looks down +z with y down.
OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


def is_rotation(r: np.ndarray, tol: float = 1e-6) -> bool:
    """True when ``r`` is a proper 3x3 rotation (orthonormal, det +1) to ``tol``."""
    r = np.asarray(r, float)
    return (
        r.shape == (3, 3)
        and bool(np.all(np.isfinite(r)))
        and np.allclose(r.T @ r, np.eye(3), atol=tol)
        and abs(np.linalg.det(r) - 1.0) < tol * 10
    )


def invert_rigid(t: np.ndarray) -> np.ndarray:
    """Inverse of a 4x4 rigid transform ``[[R, t], [0, 1]]``."""
    t = np.asarray(t, float)
    out = np.eye(4)
    out[:3, :3] = t[:3, :3].T
    out[:3, 3] = -t[:3, :3].T @ t[:3, 3]
    return out


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """``camera_to_world`` (OpenCV axes) of a camera at ``eye`` looking at ``target``; image up ~ ``up``."""
    eye, target, up = (np.asarray(x, float) for x in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking along `up`: pick any perpendicular
        x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = x, y, z, eye
    return c2w


@dataclass
class Camera:
    """A pinhole camera: intrinsics ``K`` (3x3, pixels), image size, and pose ``camera_to_world``.

    ``distortion`` (optional) holds the OpenCV lens-distortion coefficients ``(k1, k2, p1, p2[, k3, k4,
    k5, k6])`` of the *raw* image (a COLMAP OPENCV / RADIAL camera). Everything else here (``P``,
    ``project``) is the pinhole model of the undistorted image, which
    ``detector.image_io.undistort_image`` makes with the same ``K``; the pipeline only ever sees
    undistorted images.
    """

    K: np.ndarray
    width: int
    height: int
    camera_to_world: np.ndarray = field(default_factory=lambda: np.eye(4))
    distortion: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, float).reshape(3, 3)
        self.camera_to_world = np.asarray(self.camera_to_world, float).reshape(4, 4)
        self.width, self.height = int(self.width), int(self.height)
        if self.distortion is not None:
            self.distortion = np.asarray(self.distortion, float).reshape(-1)
            if self.distortion.size not in (4, 5, 8):
                raise ValueError(f"distortion must have 4, 5 or 8 OpenCV coefficients, got {self.distortion.size}")

    @classmethod
    def from_opengl(cls, K: np.ndarray, width: int, height: int, camera_to_world_gl: np.ndarray,
                    distortion: np.ndarray | None = None) -> "Camera":
        """From a nerfstudio / instant-ngp ``transform_matrix`` (OpenGL axes: x right, y up, z back)."""
        c2w = np.asarray(camera_to_world_gl, float).reshape(4, 4) @ OPENGL_TO_OPENCV
        return cls(K, width, height, c2w, distortion)

    @property
    def world_to_camera(self) -> np.ndarray:
        return invert_rigid(self.camera_to_world)

    @property
    def center(self) -> np.ndarray:
        """Optical centre in world coordinates (metres)."""
        return self.camera_to_world[:3, 3].copy()

    @property
    def P(self) -> np.ndarray:
        """3x4 projection matrix ``K [R | t]``."""
        return self.K @ self.world_to_camera[:3, :]

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """World points ``(..., 3)`` in camera coordinates ``(..., 3)``."""
        w2c = self.world_to_camera
        return np.asarray(points, float) @ w2c[:3, :3].T + w2c[:3, 3]

    def in_front(self, points: np.ndarray, min_depth: float = 1e-9) -> np.ndarray:
        """Boolean ``(...)``: the points' depth ``z`` in the camera exceeds ``min_depth``."""
        return self.to_camera(points)[..., 2] > min_depth

    def project(self, points: np.ndarray) -> np.ndarray:
        """Pixel coordinates ``(..., 2)`` of world points ``(..., 3)`` (no in-front check)."""
        pc = self.to_camera(points) @ self.K.T
        return pc[..., :2] / pc[..., 2:3]



def triangulate_rays(origins: np.ndarray, directions: np.ndarray, weights: np.ndarray | None = None,
                     ridge: float = 0.0) -> np.ndarray:
    """Least-squares closest point (..., 3) to rays ``origins + t directions``, batched over leading axes.

    ``origins`` and unit ``directions`` (..., M, 3), metres; ``weights`` (..., M) (default 1; rays of weight 0
    are ignored). Minimises ``sum_m w_m |(I - d_m d_m^T)(x - o_m)|^2``; ``ridge`` adds ``ridge * I`` to the
    normal matrix, which keeps a degenerate set of rays (all parallel) solvable at a negligible bias.
    """
    o = np.asarray(origins, float)
    d = np.asarray(directions, float)
    w = np.ones(o.shape[:-1]) if weights is None else np.asarray(weights, float)
    proj = np.eye(3) - d[..., :, None] * d[..., None, :]  # (..., M, 3, 3)
    a = np.einsum("...m,...mij->...ij", w, proj)
    b = np.einsum("...m,...mij,...mj->...i", w, proj, o)
    if ridge:
        a = a + ridge * np.eye(3)
    return np.linalg.solve(a, b[..., None])[..., 0]
