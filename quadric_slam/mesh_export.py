"""Export ellipsoids as one triangle mesh (``.ply`` or ``.glb``) with per-object vertex colours.

Each ellipsoid is a ``trimesh`` icosphere scaled by its radii, rotated by its
rotation and moved to its centre (metres, world frame).
"""
from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import trimesh

from .ellipsoid import Ellipsoid
from .scene_io import atomic_write_bytes

ICOSPHERE_SUBDIVISIONS = 3  # 642 vertices, 1280 faces per object


def ellipsoids_mesh(ellipsoids: Sequence[Ellipsoid], colors: np.ndarray | None = None,
                    subdivisions: int = ICOSPHERE_SUBDIVISIONS) -> trimesh.Trimesh:
    """One mesh holding every ellipsoid; ``colors`` (N, 3) uint8 per object (default grey)."""
    unit = trimesh.creation.icosphere(subdivisions=subdivisions)
    nv = len(unit.vertices)
    n = len(ellipsoids)
    if n == 0:
        return trimesh.Trimesh(vertices=np.zeros((0, 3)), faces=np.zeros((0, 3), np.int64), process=False)
    radii = np.stack([e.radii for e in ellipsoids])[:, None, :]
    rot = np.stack([e.rotation for e in ellipsoids])
    ctr = np.stack([e.center for e in ellipsoids])[:, None, :]
    verts = np.einsum("nij,nvj->nvi", rot, unit.vertices[None] * radii) + ctr  # x = c + R diag(r) u
    faces = unit.faces[None] + (np.arange(n) * nv)[:, None, None]
    cols = np.full((n, 3), 180, np.uint8) if colors is None else np.asarray(colors, np.uint8).reshape(n, 3)
    vcol = np.concatenate([np.repeat(cols, nv, axis=0), np.full((n * nv, 1), 255, np.uint8)], axis=1)
    return trimesh.Trimesh(vertices=verts.reshape(-1, 3), faces=faces.reshape(-1, 3), vertex_colors=vcol, process=False)


def export_ellipsoids(path: str | os.PathLike, ellipsoids: Sequence[Ellipsoid], colors: np.ndarray | None = None) -> None:
    """Write the mesh of :func:`ellipsoids_mesh` atomically; the format follows the suffix (``.ply``, ``.glb``...)."""
    path = Path(path)
    file_type = path.suffix.lstrip(".").lower() or "ply"
    data = ellipsoids_mesh(ellipsoids, colors).export(file_type=file_type)
    atomic_write_bytes(path, data if isinstance(data, bytes) else data.encode())
