"""Hypothesis strategies shared by the quadric_slam property tests."""
from __future__ import annotations

import numpy as np
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from quadric_slam.camera import Camera, look_at


@st.composite
def ellipses(draw, center=500.0, axis_min=0.5, axis_max=300.0, max_ratio=50.0):
    """Normalised ellipses (cx, cy, a, b, theta): a in [axis_min, axis_max], a/b in [1, max_ratio]."""
    cx = draw(st.floats(-center, center))
    cy = draw(st.floats(-center, center))
    a = draw(st.floats(axis_min, axis_max))
    ratio = draw(st.floats(1.0, max_ratio))
    b = max(a / ratio, axis_min)
    theta = draw(st.floats(-np.pi / 2, np.pi / 2, exclude_min=True))
    return np.array([cx, cy, max(a, b), min(a, b), theta])


@st.composite
def rotations(draw):
    """Uniform-ish proper rotations from a (non-degenerate) quaternion."""
    q = np.array([draw(st.floats(-1, 1)) for _ in range(4)])
    if np.linalg.norm(q) < 0.1:
        q = np.array([1.0, 0.0, 0.0, 0.0]) + q
    return Rotation.from_quat(q / np.linalg.norm(q)).as_matrix()


@st.composite
def unit_vectors(draw):
    v = np.array([draw(st.floats(-1, 1)) for _ in range(3)])
    if np.linalg.norm(v) < 0.1:
        v = v + np.array([0.0, 0.0, 1.0])
    return v / np.linalg.norm(v)


def camera_looking_at(target, direction, distance, focal=500.0, width=640, height=480, offset=(0.0, 0.0, 0.0)):
    """A camera ``distance`` away from ``target`` along ``direction``, looking at ``target + offset``."""
    eye = np.asarray(target, float) + distance * np.asarray(direction, float)
    k = np.array([[focal, 0.0, (width - 1) / 2], [0.0, focal * 1.05, (height - 1) / 2], [0.0, 0.0, 1.0]])
    up = (0.0, 0.0, 1.0) if abs(direction[2]) < 0.95 else (0.0, 1.0, 0.0)
    return Camera(k, width, height, look_at(eye, np.asarray(target, float) + np.asarray(offset, float), up))
