"""Ellipsoids and their dual quadrics.

An ellipsoid has ``center`` (3, metres), ``radii`` (3, > 0) and ``rotation`` R
(3x3 proper; column i is the direction of the axis with ``radii[i]``). Its dual
quadric is ``Q* = T diag(r0^2, r1^2, r2^2, -1) T^T`` with ``T = [[R, c], [0, 1]]``,
and its image in a camera is the ellipse of the dual conic ``C* = P Q* P^T``
(:mod:`quadric_slam.projection`: the one projection and validity rule).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import Camera
from .ellipse import dual_conic_to_ellipse
from .errors import GeometryError
from .projection import project_dual_quadrics


def dual_quadric_from_parts(center: np.ndarray, radii: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """``Q*`` (4x4) of the ellipsoid ``(center, radii, rotation)``, batched over leading dims."""
    c = np.asarray(center, float)
    r = np.asarray(radii, float)
    rot = np.asarray(rotation, float)
    shape = (rot * (r[..., None, :] ** 2)) @ np.swapaxes(rot, -1, -2)  # R diag(r^2) R^T
    q = np.empty(c.shape[:-1] + (4, 4))
    q[..., :3, :3] = shape - c[..., :, None] * c[..., None, :]
    q[..., :3, 3] = -c
    q[..., 3, :3] = -c
    q[..., 3, 3] = -1.0
    return q


def parts_from_dual_quadric(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(center, radii, rotation)`` from a 4x4 dual quadric given up to scale.

    Radii come sorted in decreasing order; the rotation is made proper.
    Raises :class:`GeometryError` when ``Q*`` is not a real ellipsoid.
    """
    q = np.asarray(q, float)
    q = 0.5 * (q + q.T)
    if abs(q[3, 3]) < 1e-300 or not np.all(np.isfinite(q)):
        raise GeometryError("dual quadric is not an ellipsoid (Q*[3,3] = 0)")
    q = q / -q[3, 3]
    c = -q[:3, 3]
    shape = q[:3, :3] + np.outer(c, c)
    w, v = np.linalg.eigh(shape)
    if w[0] <= 0:
        raise GeometryError("dual quadric is not an ellipsoid (its shape matrix is not positive definite)")
    order = np.argsort(w)[::-1]
    w, v = w[order], v[:, order]
    if np.linalg.det(v) < 0:
        v[:, 2] = -v[:, 2]
    return c, np.sqrt(w), v


@dataclass
class Ellipsoid:
    """A 3D ellipsoid (metres); see the module docstring for conventions."""

    center: np.ndarray
    radii: np.ndarray
    rotation: np.ndarray

    def __post_init__(self) -> None:
        self.center = np.asarray(self.center, float).reshape(3)
        self.radii = np.asarray(self.radii, float).reshape(3)
        self.rotation = np.asarray(self.rotation, float).reshape(3, 3)

    @classmethod
    def from_dual_quadric(cls, q: np.ndarray) -> "Ellipsoid":
        return cls(*parts_from_dual_quadric(q))

    def dual_quadric(self) -> np.ndarray:
        return dual_quadric_from_parts(self.center, self.radii, self.rotation)

    @property
    def shape_matrix(self) -> np.ndarray:
        """``R diag(r^2) R^T``: the ellipsoid is ``(x-c)^T S^-1 (x-c) <= 1``."""
        return (self.rotation * self.radii**2) @ self.rotation.T

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Boolean ``(...)``: the points lie inside or on the ellipsoid."""
        local = (np.asarray(points, float) - self.center) @ self.rotation
        return np.sum((local / self.radii) ** 2, axis=-1) <= 1.0

    def min_depth(self, camera: Camera) -> float:
        """The smallest camera depth ``z`` over the ellipsoid (its support in the -z direction)."""
        w2c = camera.world_to_camera
        n = w2c[2, :3]  # world direction of the camera's +z axis
        depth_c = float(n @ self.center + w2c[2, 3])
        return depth_c - float(np.sqrt(n @ self.shape_matrix @ n))

    def project(self, camera: Camera) -> np.ndarray:
        """The image ellipse ``(cx, cy, a, b, theta)`` of this ellipsoid: ``C* = P Q* P^T``.

        Raises :class:`GeometryError` when the ellipsoid does not project (the validity rule of
        :mod:`quadric_slam.projection`: not wholly in front of the camera, e.g. the camera centre inside it).
        """
        return project_ellipsoids([self], camera)[0]

    def surface_points(self, n_u: int = 32, n_v: int = 16) -> np.ndarray:
        """Points on the surface, ``(n_u * n_v, 3)``, on a latitude-longitude grid."""
        u = np.linspace(0, 2 * np.pi, n_u, endpoint=False)
        v = np.linspace(0, np.pi, n_v + 2)[1:-1]
        uu, vv = np.meshgrid(u, v)
        unit = np.stack([np.cos(uu) * np.sin(vv), np.sin(uu) * np.sin(vv), np.cos(vv)], -1).reshape(-1, 3)
        return self.center + (unit * self.radii) @ self.rotation.T


def _not_projecting(ellipsoid: Ellipsoid, camera: Camera) -> GeometryError:
    """Why an ellipsoid fails the validity rule, as the error to raise."""
    if bool(ellipsoid.contains(camera.center)):
        return GeometryError("the camera centre lies inside the ellipsoid")
    return GeometryError("the ellipsoid is (partly) behind the camera")


def project_ellipsoids(ellipsoids: list[Ellipsoid], camera: Camera) -> np.ndarray:
    """Image ellipses ``(N, 5)`` of many ellipsoids in one camera: ``C* = P Q* P^T``
    (:func:`quadric_slam.projection.project_dual_quadrics`). Raises :class:`GeometryError` if one does not
    project (not wholly in front of the camera)."""
    if not ellipsoids:
        return np.zeros((0, 5))
    q = dual_quadric_from_parts(
        np.stack([e.center for e in ellipsoids]),
        np.stack([e.radii for e in ellipsoids]),
        np.stack([e.rotation for e in ellipsoids]),
    )
    image = project_dual_quadrics(camera.P, q)
    if not np.all(image.valid):
        raise _not_projecting(ellipsoids[int(np.argmin(image.valid))], camera)
    return dual_conic_to_ellipse(image.dual_conic)
