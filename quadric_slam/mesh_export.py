"""Export ellipsoids as one triangle mesh (``.ply``, or any format ``trimesh`` writes) with per-object
vertex colours.

Each ellipsoid is an icosphere (:func:`unit_icosphere`, the same vertices and faces as
``trimesh.creation.icosphere``) scaled by its radii, rotated by its rotation and moved to its centre
(metres, world frame). A ``.ply`` is written here (binary little-endian: float32 ``x y z``, uint8
``red green blue alpha`` per vertex, uint8-counted int32 faces); other suffixes go through ``trimesh``.
Why not always ``trimesh``: importing it costs 1-4 s on this project's 2-core machines, and
``localize`` writes the mesh on every run.
"""
from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from .ellipsoid import Ellipsoid
from .scene_io import atomic_write_bytes

ICOSPHERE_SUBDIVISIONS = 3  # 642 vertices, 1280 faces per object


@dataclass(frozen=True)
class TriangleMesh:
    """``vertices`` (V, 3) float64 metres, ``faces`` (F, 3) int64 (counter-clockwise seen from outside),
    ``vertex_colors`` (V, 4) uint8 RGBA."""

    vertices: np.ndarray
    faces: np.ndarray
    vertex_colors: np.ndarray


def _icosahedron() -> tuple[np.ndarray, np.ndarray]:
    t = (1.0 + np.sqrt(5.0)) / 2.0
    v = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                  [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], float)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
                  [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
                  [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], np.int64)
    return v / np.linalg.norm(v, axis=1, keepdims=True), f


@lru_cache(maxsize=8)
def unit_icosphere(subdivisions: int = ICOSPHERE_SUBDIVISIONS) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) on the unit sphere and faces (F, 3) of an icosahedron subdivided ``subdivisions``
    times (each triangle into four at its edges' midpoints, pushed onto the sphere): 10 * 4^k + 2 vertices,
    20 * 4^k faces. Read-only arrays."""
    v, f = _icosahedron()
    for _ in range(subdivisions):
        edges = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)  # (3F, 2): edges ab, bc, ca
        unique, inverse = np.unique(edges, axis=0, return_inverse=True)
        mid = v[unique].mean(axis=1)
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        m = len(v) + inverse.reshape(-1, 3)  # midpoint ids of ab, bc, ca per face
        a, b, c = f.T
        ab, bc, ca = m.T
        f = np.concatenate([np.stack([a, ab, ca], 1), np.stack([b, bc, ab], 1),
                            np.stack([c, ca, bc], 1), np.stack([ab, bc, ca], 1)])
        v = np.concatenate([v, mid])
    v.setflags(write=False)
    f.setflags(write=False)
    return v, f


def ellipsoids_mesh(ellipsoids: Sequence[Ellipsoid], colors: np.ndarray | None = None,
                    subdivisions: int = ICOSPHERE_SUBDIVISIONS) -> TriangleMesh:
    """One mesh holding every ellipsoid; ``colors`` (N, 3) uint8 per object (default grey)."""
    unit_v, unit_f = unit_icosphere(subdivisions)
    nv = len(unit_v)
    n = len(ellipsoids)
    if n == 0:
        return TriangleMesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 4), np.uint8))
    radii = np.stack([e.radii for e in ellipsoids])[:, None, :]
    rot = np.stack([e.rotation for e in ellipsoids])
    ctr = np.stack([e.center for e in ellipsoids])[:, None, :]
    verts = np.einsum("nij,nvj->nvi", rot, unit_v[None] * radii) + ctr  # x = c + R diag(r) u
    faces = unit_f[None] + (np.arange(n) * nv)[:, None, None]
    cols = np.full((n, 3), 180, np.uint8) if colors is None else np.asarray(colors, np.uint8).reshape(n, 3)
    vcol = np.concatenate([np.repeat(cols, nv, axis=0), np.full((n * nv, 1), 255, np.uint8)], axis=1)
    return TriangleMesh(verts.reshape(-1, 3), faces.reshape(-1, 3), vcol)


def ply_bytes(mesh: TriangleMesh) -> bytes:
    """The mesh as a binary little-endian PLY (float32 positions, uint8 RGBA per vertex)."""
    header = ("ply\nformat binary_little_endian 1.0\ncomment ellipsoids (metres, world frame)\n"
              f"element vertex {len(mesh.vertices)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar alpha\n"
              f"element face {len(mesh.faces)}\nproperty list uchar int vertex_indices\nend_header\n")
    vertex = np.empty(len(mesh.vertices), [("xyz", "<f4", 3), ("rgba", "u1", 4)])
    vertex["xyz"] = mesh.vertices
    vertex["rgba"] = mesh.vertex_colors
    face = np.empty(len(mesh.faces), [("n", "u1"), ("idx", "<i4", 3)])
    face["n"] = 3
    face["idx"] = mesh.faces
    return header.encode("ascii") + vertex.tobytes() + face.tobytes()


def export_ellipsoids(path: str | os.PathLike, ellipsoids: Sequence[Ellipsoid],
                      colors: np.ndarray | None = None) -> None:
    """Write the mesh of :func:`ellipsoids_mesh` atomically; the format follows the suffix (``.ply`` here,
    ``.glb``, ``.obj``, ... through ``trimesh``)."""
    path = Path(path)
    file_type = path.suffix.lstrip(".").lower() or "ply"
    mesh = ellipsoids_mesh(ellipsoids, colors)
    if file_type == "ply":
        atomic_write_bytes(path, ply_bytes(mesh))
        return
    import trimesh

    data = trimesh.Trimesh(vertices=mesh.vertices, faces=mesh.faces, vertex_colors=mesh.vertex_colors,
                           process=False).export(file_type=file_type)
    atomic_write_bytes(path, data if isinstance(data, bytes) else data.encode())
