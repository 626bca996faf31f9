"""Random single- and multi-object configurations for the initialisation and refinement tests."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from quadric_slam.camera import Camera, look_at
from quadric_slam.ellipse import normalize_ellipses
from quadric_slam.ellipsoid import Ellipsoid

K_DEFAULT = np.array([[600.0, 0.0, 319.5], [0.0, 610.0, 239.5], [0.0, 0.0, 1.0]])


def random_ellipsoid(rng: np.random.Generator, center_scale: float = 0.1, radius_range=(0.02, 0.06)) -> Ellipsoid:
    rot = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
    return Ellipsoid(rng.normal(scale=center_scale, size=3), rng.uniform(*radius_range, size=3), rot)


def cameras_around(rng: np.random.Generator, target: np.ndarray, n: int, *, clearance=(0.3, 1.5), extent: float = 0.06,
                   k: np.ndarray = K_DEFAULT, aim_jitter: float = 0.02) -> list[Camera]:
    """``n`` cameras ``clearance`` m beyond a sphere of radius ``extent`` around ``target``, looking at it."""
    cams = []
    for _ in range(n):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        eye = np.asarray(target, float) + d * (extent + rng.uniform(*clearance))
        up = (0.0, 0.0, 1.0) if abs(d[2]) < 0.95 else (0.0, 1.0, 0.0)
        cams.append(Camera(k, 640, 480, look_at(eye, np.asarray(target) + rng.normal(scale=aim_jitter, size=3), up)))
    return cams


def noisy(ellipses: np.ndarray, rng: np.random.Generator, sigma_px: float) -> np.ndarray:
    """Gaussian noise on (cx, cy, a, b) in px and on theta by sigma / a; normalised."""
    e = np.array(ellipses, float, copy=True)
    e[..., :4] += rng.normal(scale=sigma_px, size=e[..., :4].shape)
    e[..., 2:4] = np.maximum(e[..., 2:4], 1.0)
    e[..., 4] += rng.normal(size=e[..., 4].shape) * sigma_px / e[..., 2]
    return normalize_ellipses(e)


def perturbed(e: Ellipsoid, rng: np.random.Generator, center_m: float = 0.005, rot_rad: float = 0.1,
              log_radius: float = 0.1) -> Ellipsoid:
    dr = Rotation.from_rotvec(rng.normal(scale=rot_rad, size=3)).as_matrix()
    return Ellipsoid(e.center + rng.normal(scale=center_m, size=3),
                     e.radii * np.exp(rng.normal(scale=log_radius, size=3)), e.rotation @ dr)


def grid_objects(rng: np.random.Generator, n: int, spacing: float = 0.12) -> list[Ellipsoid]:
    """``n`` non-overlapping ellipsoids (radii 2-4 cm) on a jittered grid centred at the origin."""
    side = int(np.ceil(n ** (1 / 3)))
    idx = np.stack(np.meshgrid(*[np.arange(side)] * 3, indexing="ij"), -1).reshape(-1, 3)[:n]
    centers = (idx - (side - 1) / 2) * spacing + rng.uniform(-0.01, 0.01, size=(n, 3))
    return [Ellipsoid(c, rng.uniform(0.02, 0.04, 3),
                      Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix())
            for c in centers]
