"""Fruit-scene renderer: the SOF analogue (2D sets) and the multi-view 3D test sets.

``python -m eval generate-fruit --out DIR [--train-images 3040] [--test-images 505] [--val-images 200]
[--views-per-scene 4] [--scenes-3d 24] [--views-3d 3] [--views-3d-10 10] [--only-3d]
[--image-size 128] [--domain-randomize [--real-root DIR]] [--seed 0] [--workers 1]``

A *scene* is a cluster of ellipsoidal fruit among leaves (planar lenses) and
branches/stems (capsules), seen by pinhole cameras at known poses and rendered
by exact ray casting (:mod:`eval.render`) at 128 x 128 (``--image-size N``: N x N)
with Lambertian shading, colour texture and an out-of-focus orchard background
(:mod:`eval.textures`). ``--train-images 0`` / ``--test-images 0`` / ``--val-images 0`` / ``--scenes-3d 0``
skip that part (``--only-3d``: both 2D splits).

- **Image size** ``--image-size N`` (default 128): the same scenes and cameras
  (every random draw is independent of N), with the focal length times N/128 and
  the principal point at ((N-1)/2, (N-1)/2), so every ellipse is the 128-px one
  scaled about the top-left pixel corner: ``c' + 0.5 = (N/128)(c + 0.5)``, axes x
  N/128. Sizes defined in pixels (the final blur, the background's blobs, trunks
  and defocus) scale with N/128; noise grids are given per image. Visibility
  (r_o, from the id buffer) is re-measured at N, so which objects pass the
  r_o / pixel thresholds can differ by a few near the limits. ``gt.json`` does not
  depend on N.
- **Look** ``--domain-randomize`` (default off): the same fruit, branches, stems
  and cameras, with 15-50 more leaves and 12-34 leaves between the cluster and
  the cameras, randomised fruit colours and textures, sun (cast shadows) /
  shade / overcast light and real-photo (train-split, fruit-free) or procedural
  backgrounds; see :mod:`eval.domain_randomization`. Camera effects are left to
  the detector's augmentation. ``--real-root`` (default ``../shared/data/real``).

Parameter choices (the paper's SOF set was rendered in Unreal Engine; these are ours):

- **Fruit kinds** (radii in metres, sorted ``r0 > r1 > r2``, all within 3-5 cm;
  every relative gap >= 6 %, so all are triaxial and 3D orientation is defined):
  near-round ``apple`` (r0 3.8-5.0 cm), ``orange`` (3.6-4.8), ``peach`` (3.6-4.3)
  with r1 = r0 (1 - g1), r2 = r1 (1 - g2), g ~ U(0.06, 0.08); elongated ``pear``
  (r0 4.6-5.0, r1/r0 0.70-0.76, r2/r1 0.88-0.93), ``lemon`` (4.2-4.8, 0.70-0.78,
  0.90-0.94), ``mango`` (4.6-5.0, 0.72-0.80, 0.82-0.88); r2 is raised to 3 cm
  where it would fall below. At 128 px a fruit spans about 20-40 px, so the near-round
  kinds' axis gaps (~6-8 %) are under a pixel: their image orientation (and 3D
  rotation) is essentially unobservable; only the elongated kinds' is. ``gt.json``
  stores each object's ``kind``.
- **Cluster**: 6-20 fruit (2D sets) or 8-20 (3D sets), grown by attaching each new fruit
  to a random earlier one at a gap of 0-1.5 cm between bounding spheres (no
  interpenetration); a primary kind per cluster (75 % of its fruit; the rest random).
  Near-round fruit get a uniformly random rotation; elongated fruit hang with
  the long axis within 75 deg of vertical, random spin about it.
- **Occluders** (default look; more with ``--domain-randomize``): 25-60 leaves (half-length 3.5-6.5 cm,
  half-width 0.4-0.55 of it, random orientation, centres within the cluster radius + 7 cm and outside every
  fruit's bounding sphere), 1-3 branches (capsules, radius 0.6-1.5 cm, 30-80 cm
  long, through the upper part of the cluster, clear of every fruit) and one
  stem per fruit (radius 2-3 mm, 1.5-3.5 cm above the fruit).
- **Cameras**: 128 x 128 (scaled as above), principal point at the image centre (63.5, 63.5); one
  focal length per scene chosen so the cluster's bounding sphere fills 75-105 %
  of the half-width at the scene's base distance d0 ~ U(max(0.3, R_occluders +
  0.05), 1.5) m; each view at d0 x U(0.85, 1.15) clipped to [0.3, 1.5] m,
  elevation -30..30 deg, azimuths over an arc of 60-200 deg (2D sets) or evenly
  over 120 deg with +-8 deg jitter (3D sets; ``--arc-3d A``: over A deg, jitter +-A/15,
  elevation +-min(30, A/4): 40 gives a narrow baseline), looking at the cluster centre
  (jitter 0.1 R), roll +-10 deg. The 3-view set's cameras are a subset (first,
  middle, last) of the 10-view set's.
- **Light** (default look): one sun direction per scene (elevation 20-80 deg), ambient 0.30-0.45,
  diffuse 0.6-0.85; Lambertian for all; a small specular highlight on fruit; no cast shadows.
- **Annotations**: per view, the whole ellipse of every fruit by exact projection
  ``C* = P Q* P^T`` (``quadric_slam.ellipsoid.project_ellipsoids``); visible
  mask from the id buffer; r_o as in :mod:`eval.coco_io`. The COCO sets keep
  objects with r_o >= 0.3 and at least 10 visible pixels; gt.json keeps all.

Output layout: ``DIR/train/annotations.json`` + ``DIR/train/images/000000.png``...,
``DIR/train/scenes.json`` (per scene: ellipsoids and cameras), the same for
``DIR/test``, and ``DIR/scenes3d_3view/setting_00/{view_000.png, ..., poses.json,
gt.json}`` (+ ``DIR/scenes3d_3view/annotations.json`` over all its views, file
names ``setting_00/view_000.png``), likewise ``DIR/scenes3d_10view``.
Every scene is seeded from ``(seed, set, scene index)`` (the domain-randomised
look from its own stream of the same scene): the bytes do not depend on the
worker count. With the default flags the output is byte-identical to the
renderer before ``--image-size`` and ``--domain-randomize`` existed.
"""
from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass, field
from multiprocessing import Pool
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from quadric_slam.camera import Camera, look_at
from quadric_slam.ellipsoid import Ellipsoid, project_ellipsoids
from quadric_slam.scene_io import atomic_write_json

from . import domain_randomization as dr
from .coco_io import CocoBuilder, gt_dict, object_annotations, poses_dict, to_uint8, write_png_atomic
from .render import KIND_CAPSULE, KIND_ELLIPSOID, KIND_LEAF, Primitives, cast
from .textures import hsv_color, orchard_background, value_noise

IMAGE_SIZE = 128
MIN_VISIBILITY = 0.3
MIN_VISIBLE_PIXELS = 10

NEAR_ROUND = ("apple", "orange", "peach")
ELONGATED = ("pear", "lemon", "mango")
KINDS = NEAR_ROUND + ELONGATED
# kind -> (r0 range [m], r1/r0 range, r2/r1 range)
RADII = {
    "apple": ((0.038, 0.050), (0.92, 0.94), (0.92, 0.94)),
    "orange": ((0.036, 0.048), (0.92, 0.94), (0.92, 0.94)),
    "peach": ((0.036, 0.043), (0.92, 0.94), (0.92, 0.94)),
    "pear": ((0.046, 0.050), (0.70, 0.76), (0.88, 0.93)),
    "lemon": ((0.042, 0.048), (0.70, 0.78), (0.90, 0.94)),
    "mango": ((0.046, 0.050), (0.72, 0.80), (0.82, 0.88)),
}
# kind -> (base HSV, second HSV for blush/gradient)
COLORS = {
    "apple": ((0.99, 0.85, 0.75), (0.16, 0.70, 0.80)),
    "orange": ((0.07, 0.92, 0.95), (0.09, 0.85, 0.90)),
    "peach": ((0.08, 0.60, 0.95), (0.00, 0.75, 0.80)),
    "pear": ((0.18, 0.65, 0.75), (0.13, 0.70, 0.85)),
    "lemon": ((0.15, 0.85, 0.95), (0.19, 0.80, 0.85)),
    "mango": ((0.25, 0.75, 0.60), (0.04, 0.80, 0.85)),
}
SPLIT_STREAM = {"train": 1, "test": 2, "3d": 3, "val": 4}  # val: training-time validation, never the test split


@dataclass
class FruitCluster:
    """One scene's geometry (world metres, cluster centred at the origin, +z up) and appearance."""

    prims: Primitives
    kinds: list[str]
    radius: float  # bounding radius of the fruit
    occluder_radius: float  # bounding radius of everything
    light: np.ndarray  # unit direction toward the sun
    ambient: float
    diffuse: float
    fruit_colors: np.ndarray  # (N, 2, 3) RGB base and second colour
    fruit_pattern: np.ndarray  # (N, 3, 4) three (frequency vector, phase) rows per fruit
    leaf_colors: np.ndarray  # (M, 3)
    capsule_colors: np.ndarray  # (K, 3)
    dr: "dr.SceneLook | None" = field(default=None)  # domain-randomised look (None: the default look)

    @property
    def ellipsoids(self) -> list[Ellipsoid]:
        p = self.prims
        return [Ellipsoid(p.centers[i], p.radii[i], p.rotations[i]) for i in range(len(p.centers))]


def sample_radii(rng: np.random.Generator, kind: str) -> np.ndarray:
    """Radii (3,) in metres, decreasing, of one fruit of ``kind`` (see the module docstring)."""
    (lo, hi), (g1lo, g1hi), (g2lo, g2hi) = RADII[kind]
    r0 = rng.uniform(lo, hi)
    r1 = r0 * rng.uniform(g1lo, g1hi)
    r2 = max(r1 * rng.uniform(g2lo, g2hi), 0.030)
    return np.array([r0, r1, r2])


def sample_rotation(rng: np.random.Generator, kind: str) -> np.ndarray:
    """Rotation (3x3, columns = axes of r0, r1, r2): uniform for near-round, hanging for elongated fruit."""
    if kind in NEAR_ROUND:
        return Rotation.random(random_state=rng).as_matrix()
    tilt = np.deg2rad(rng.uniform(0, 75))
    az = rng.uniform(0, 2 * np.pi)
    major = np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), -np.cos(tilt)])
    helper = np.array([1.0, 0.0, 0.0]) if abs(major[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(major, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(major, e1)
    spin = rng.uniform(0, 2 * np.pi)
    a1 = np.cos(spin) * e1 + np.sin(spin) * e2
    a2 = np.cross(major, a1)
    return np.stack([major, a1, a2], axis=1)


def _unit(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    v = rng.standard_normal((3,) if n is None else (n, 3))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _segment_point_distance(p0: np.ndarray, p1: np.ndarray, pts: np.ndarray) -> np.ndarray:
    d = p1 - p0
    s = np.clip((pts - p0) @ d / (d @ d), 0.0, 1.0)
    return np.linalg.norm(pts - (p0 + s[:, None] * d), axis=1)


def sample_cluster(rng: np.random.Generator, n_min: int = 6, n_max: int = 20,
                   primary: str | None = None) -> FruitCluster:
    """A random fruit cluster with its leaves, branches and stems (see the module docstring)."""
    n = int(rng.integers(n_min, n_max + 1))
    primary = primary or KINDS[int(rng.integers(len(KINDS)))]
    kinds = [primary if rng.random() < 0.75 else KINDS[int(rng.integers(len(KINDS)))] for _ in range(n)]
    radii = np.stack([sample_radii(rng, k) for k in kinds])
    rots = np.stack([sample_rotation(rng, k) for k in kinds])
    bound = radii[:, 0]  # bounding-sphere radius = the largest radius

    centers = np.zeros((n, 3))
    placed = 1
    for i in range(1, n):
        # several candidate spots touching a random earlier fruit; keep the one nearest the centroid (compact)
        centroid = centers[:placed].mean(axis=0)
        best, best_dist = None, np.inf
        for _attempt in range(40):
            j = int(rng.integers(placed))
            direction = _unit(rng)
            direction[2] = direction[2] * 0.7 - 0.1  # flatter, slightly hanging
            direction /= np.linalg.norm(direction)
            c = centers[j] + direction * (bound[i] + bound[j] + rng.uniform(0.0, 0.015))
            if np.all(np.linalg.norm(centers[:placed] - c, axis=1) >= bound[:placed] + bound[i]):
                dist = float(np.linalg.norm(c - centroid))
                if dist < best_dist:
                    best, best_dist = c, dist
        if best is not None:
            centers[i] = best
        else:  # cluster too crowded at this size: keep what was placed
            kinds, radii, rots, bound = kinds[:placed], radii[:placed], rots[:placed], bound[:placed]
            break
        placed += 1
    centers = centers[:placed]
    centers -= centers.mean(axis=0)
    n = placed
    radius = float(np.max(np.linalg.norm(centers, axis=1) + bound))

    # leaves: lens shapes around and among the fruit
    m = int(rng.integers(25, 61))
    leaf_zone = radius + 0.07
    lc, tries = [], 0
    while len(lc) < m and tries < 50 * m:
        tries += 1
        p = _unit(rng) * leaf_zone * rng.random() ** (1 / 3)
        if np.all(np.linalg.norm(centers - p, axis=1) > bound + 0.01):
            lc.append(p)
    lc = np.array(lc).reshape(-1, 3)
    m = len(lc)
    e1 = _unit(rng, m)
    e2 = np.cross(e1, _unit(rng, m))
    e2 /= np.linalg.norm(e2, axis=1, keepdims=True)
    half_length = rng.uniform(0.035, 0.065, m)
    half_width = half_length * rng.uniform(0.4, 0.55, m)

    # branches through the upper cluster, clear of the fruit
    p0s, p1s, crs = [], [], []
    for _ in range(int(rng.integers(1, 4))):
        for _attempt in range(30):
            through = np.array([rng.uniform(-1, 1) * radius, rng.uniform(-1, 1) * radius,
                                rng.uniform(0.3, 1.1) * radius])
            d = _unit(rng)
            d[2] *= 0.5
            d /= np.linalg.norm(d)
            half = rng.uniform(0.15, 0.4)
            a, b = through - half * d, through + half * d
            r = rng.uniform(0.006, 0.015)
            if np.all(_segment_point_distance(a, b, centers) > bound + r + 0.003):
                p0s.append(a), p1s.append(b), crs.append(r)
                break
    # stems: from inside the fruit's top up and slightly sideways
    extent_z = np.sqrt(np.einsum("nij,nj->ni", rots**2, radii**2)[:, 2])  # support of the ellipsoid along +z
    top = centers.copy()
    top[:, 2] += 0.7 * extent_z
    stem_dir = np.column_stack([rng.normal(0, 0.3, n), rng.normal(0, 0.3, n), np.ones(n)])
    stem_dir /= np.linalg.norm(stem_dir, axis=1, keepdims=True)
    stem_end = centers.copy()
    stem_end[:, 2] += extent_z
    stem_end += stem_dir * rng.uniform(0.015, 0.035, n)[:, None]
    p0s.extend(top), p1s.extend(stem_end), crs.extend(rng.uniform(0.002, 0.003, n))
    n_branch = len(crs) - n

    prims = Primitives(
        centers, radii, rots, lc, e1, e2, half_length, half_width,
        np.array(p0s).reshape(-1, 3), np.array(p1s).reshape(-1, 3), np.array(crs),
    )
    occluder_radius = max(leaf_zone + 0.065, radius + 0.04)

    # appearance
    el = np.deg2rad(rng.uniform(20, 80))
    az = rng.uniform(0, 2 * np.pi)
    light = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    fruit_colors = np.zeros((n, 2, 3))
    for i, k in enumerate(kinds):
        (h0, s0, v0), (h1, s1, v1) = COLORS[k]
        dh = rng.normal(0, 0.015)
        fruit_colors[i, 0] = hsv_color(h0 + dh, s0 + rng.normal(0, 0.06), v0 + rng.normal(0, 0.06))
        fruit_colors[i, 1] = hsv_color(h1 + dh, s1 + rng.normal(0, 0.06), v1 + rng.normal(0, 0.06))
    pattern = np.concatenate([_unit(rng, 3 * n).reshape(n, 3, 3) * rng.uniform(1.5, 4.0, (n, 3, 1)),
                              rng.uniform(0, 2 * np.pi, (n, 3, 1))], axis=2)
    leaf_colors = np.stack([hsv_color(rng.uniform(0.22, 0.33), rng.uniform(0.5, 0.9), rng.uniform(0.3, 0.65))
                            for _ in range(m)]).reshape(-1, 3)
    capsule_colors = np.stack(
        [hsv_color(rng.uniform(0.05, 0.09), rng.uniform(0.4, 0.65), rng.uniform(0.25, 0.45)) for _ in range(n_branch)]
        + [hsv_color(rng.uniform(0.1, 0.22), rng.uniform(0.4, 0.7), rng.uniform(0.3, 0.5)) for _ in range(n)]
    )
    return FruitCluster(prims, list(kinds), radius, occluder_radius, light, rng.uniform(0.30, 0.45),
                        rng.uniform(0.6, 0.85), fruit_colors, pattern, leaf_colors, capsule_colors)


ARC_3D_DEG = 120.0  # azimuth arc of the 3D sets' views (the wide sets)


def intrinsics(focal: float, size: int = IMAGE_SIZE) -> np.ndarray:
    """K with square pixels and the principal point at the image centre ``(size - 1) / 2``."""
    c = (size - 1) / 2.0
    return np.array([[focal, 0.0, c], [0.0, focal, c], [0.0, 0.0, 1.0]])


def sample_cameras(rng: np.random.Generator, cluster: FruitCluster, n_views: int,
                   arc_deg: tuple[float, float] | None = None,
                   image_size: int = IMAGE_SIZE, elevation_deg: float = 30.0) -> tuple[np.ndarray, list[np.ndarray]]:
    """``K`` (3x3) and ``n_views`` camera_to_world poses around the cluster (see the module docstring).

    ``arc_deg=None``: azimuths sorted-uniform over a random arc of 60-200 deg; else
    evenly spaced over ``arc_deg[0]`` deg with ``+-arc_deg[1]`` deg jitter. Each view's elevation is
    drawn in ``+-elevation_deg``.
    ``image_size``: K is for ``image_size`` x ``image_size`` images; the focal length
    is the 128-px one times ``image_size / 128`` and the random draws do not depend
    on it, so every size sees the same scene through the same cameras.
    """
    d_min = max(0.3, cluster.occluder_radius + 0.05)
    d0 = rng.uniform(d_min, max(d_min, 1.5))
    fill = rng.uniform(0.75, 1.05)
    focal = fill * (IMAGE_SIZE / 2) * d0 / cluster.radius
    az0 = rng.uniform(0, 2 * np.pi)
    if arc_deg is None:
        az = az0 + np.sort(rng.uniform(0, np.deg2rad(rng.uniform(60, 200)), n_views))
    else:
        steps = np.linspace(0.0, 1.0, n_views) if n_views > 1 else np.zeros(1)
        az = az0 + np.deg2rad(arc_deg[0]) * steps + np.deg2rad(rng.uniform(-arc_deg[1], arc_deg[1], n_views))
    poses = []
    for a in az:
        el = np.deg2rad(rng.uniform(-elevation_deg, elevation_deg))
        d = float(np.clip(d0 * rng.uniform(0.85, 1.15), d_min, 1.5))
        eye = d * np.array([np.cos(el) * np.cos(a), np.cos(el) * np.sin(a), np.sin(el)])
        target = rng.normal(0.0, 0.1 * cluster.radius, 3)
        c2w = look_at(eye, target, (0.0, 0.0, 1.0))
        roll = Rotation.from_rotvec([0.0, 0.0, np.deg2rad(rng.uniform(-10, 10))]).as_matrix()
        c2w[:3, :3] = c2w[:3, :3] @ roll
        poses.append(c2w)
    return intrinsics(focal * (image_size / IMAGE_SIZE), image_size), poses


def shade(cluster: FruitCluster, hits, background: np.ndarray, rng: np.random.Generator,
          scale: float = 1.0) -> np.ndarray:
    """Colour image (H, W, 3) float in [0, 1] from the render buffers: Lambertian + texture, over ``background``.

    ``scale`` (image size / 128) scales the final blur's sigma (pixels); noise grids
    are given in cells per image and so already look the same at every size.
    """
    img = background.copy()
    light = cluster.light
    lam = np.einsum("hwi,i->hw", hits.normal, light)
    h, w = hits.kind.shape
    grain = value_noise(rng, h, w, 48) * 0.05 + rng.standard_normal((h, w)).astype(np.float32) * 0.02

    sel = hits.kind == KIND_ELLIPSOID
    if sel.any():
        i = hits.index[sel]
        q = hits.local[sel]
        pat = cluster.fruit_pattern[i]
        blotch = np.sin(np.einsum("pkj,pj->pk", pat[:, :, :3], q) + pat[:, :, 3]).mean(axis=1)  # in [-1, 1]
        kinds = np.array(cluster.kinds)[i]
        # mix of the kind's two colours: blush (apple, peach), axial gradient (mango), patches otherwise
        mix = np.clip(0.5 + 0.6 * blotch, 0, 1) * 0.35
        mix = np.where(np.isin(kinds, ("apple", "peach")), np.clip(0.5 + 0.9 * blotch, 0, 1), mix)
        mix = np.where(kinds == "mango", np.clip(0.5 + 0.8 * q[:, 0] + 0.3 * blotch, 0, 1), mix)
        base = cluster.fruit_colors[i, 0] * (1 - mix[:, None]) + cluster.fruit_colors[i, 1] * mix[:, None]
        dimple = np.where(kinds == "orange", 0.06, 0.025) * rng.standard_normal(len(i))
        diffuse = cluster.ambient + cluster.diffuse * np.clip(lam[sel], 0, None)
        view = -hits.ray_dir[sel] / np.linalg.norm(hits.ray_dir[sel], axis=1, keepdims=True)
        half = view + light
        half /= np.linalg.norm(half, axis=1, keepdims=True)
        spec = 0.25 * np.clip(np.einsum("pi,pi->p", hits.normal[sel], half), 0, 1) ** 40
        img[sel] = base * (diffuse * (1 + dimple + grain[sel]))[:, None] + spec[:, None]

    sel = hits.kind == KIND_LEAF
    if sel.any():
        i = hits.index[sel]
        x, y = hits.local[sel, 0], hits.local[sel, 1]
        rib = np.exp(-((y / 0.06) ** 2)) * 0.25  # midrib
        veins = 0.06 * np.cos(14 * (x - np.abs(y)))  # lateral veins
        diffuse = cluster.ambient + cluster.diffuse * np.abs(lam[sel])
        img[sel] = cluster.leaf_colors[i] * (diffuse * (1 + rib + veins + 2 * grain[sel]))[:, None]

    sel = hits.kind == KIND_CAPSULE
    if sel.any():
        i = hits.index[sel]
        s, ang = hits.local[sel, 0], hits.local[sel, 1]
        bark = 0.12 * np.sin(120 * s + 3 * np.sin(5 * ang)) + 0.08 * np.sin(40 * s)
        diffuse = cluster.ambient + cluster.diffuse * np.clip(lam[sel], 0, None)
        img[sel] = cluster.capsule_colors[i] * (diffuse * (1 + bark + 2 * grain[sel]))[:, None]

    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 0.5 * scale)
    img += rng.standard_normal(img.shape).astype(np.float32) * 0.01
    return np.clip(img, 0.0, 1.0)


def render_view(cluster: FruitCluster, camera: Camera, rng: np.random.Generator, prims: Primitives | None = None):
    """Render one view: ``(rgb uint8 (H, W, 3), id buffer (H, W), whole ellipses (N, 5))``.

    The default look (:func:`shade` over :func:`eval.textures.orchard_background`), or
    the domain-randomised one (:func:`eval.domain_randomization.shade_scene`) when
    ``cluster.dr`` is set. Pixel-defined shading sizes scale with ``camera.width / 128``.
    """
    prims = cluster.prims if prims is None else prims
    hits = cast(camera, prims)
    scale = camera.width / IMAGE_SIZE
    if cluster.dr is None:
        background = orchard_background(rng, camera.height, camera.width, scale)
        rgb = to_uint8(shade(cluster, hits, background, rng, scale))
    else:
        rgb = to_uint8(dr.shade_scene(cluster, hits, rng, scale, prims))
    ellipses = project_ellipsoids(cluster.ellipsoids, camera)
    return rgb, hits.object_ids, ellipses


def _view_annotations(cluster: FruitCluster, ids: np.ndarray, ellipses: np.ndarray) -> list[dict]:
    return object_annotations(ids, ellipses, min_visibility=MIN_VISIBILITY, min_area=MIN_VISIBLE_PIXELS,
                              extra=[{"kind": k} for k in cluster.kinds])


def _scene_rng(seed: int, split: str, index: int, part: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), SPLIT_STREAM[split], int(index), int(part)])


DR_PART = 1_000_000  # the scene-rng part of the domain-randomised look (views use parts 1, 2, ...)


@dataclass(frozen=True)
class RenderOptions:
    """How scenes are rendered: image size (pixels, square) and the look."""

    image_size: int = IMAGE_SIZE
    domain_randomize: bool = False
    real_root: str | None = None  # real-photo folder for domain-randomised backgrounds (None: the default location)


def _scene(seed: int, split: str, index: int, n_min: int, n_max: int, n_views: int, opts: RenderOptions,
           primary: str | None = None, arc_deg: tuple[float, float] | None = None,
           elevation_deg: float = 30.0) -> tuple[FruitCluster, np.ndarray, list[np.ndarray]]:
    """Cluster, K and poses of one scene; the geometry does not depend on ``opts`` (DR only adds leaves)."""
    rng = _scene_rng(seed, split, index, 0)
    cluster = sample_cluster(rng, n_min, n_max, primary=primary)
    K, poses = sample_cameras(rng, cluster, n_views, arc_deg=arc_deg, image_size=opts.image_size,
                              elevation_deg=elevation_deg)
    if opts.domain_randomize:
        cluster = dr.randomize_cluster(cluster, poses, _scene_rng(seed, split, index, DR_PART), opts.real_root)
    return cluster, K, poses


# ---------------------------------------------------------------------------------------------- 2D sets
def _render_2d_scene(task: tuple) -> list[dict]:
    """Worker: render scene ``index`` of a 2D split; writes its PNGs, returns per-view records."""
    out_dir, split, seed, index, first_image, n_views, opts = task
    cluster, K, poses = _scene(seed, split, index, 6, 20, n_views, opts)
    records = []
    for v, c2w in enumerate(poses):
        camera = Camera(K, opts.image_size, opts.image_size, c2w)
        rgb, ids, ellipses = render_view(cluster, camera, _scene_rng(seed, split, index, 1 + v))
        name = f"images/{first_image + v:06d}.png"
        write_png_atomic(Path(out_dir) / name, rgb)
        records.append({"file_name": name, "scene": index, "view": v, "K": K.tolist(), "camera_to_world": c2w.tolist(),
                        "annotations": _view_annotations(cluster, ids, ellipses)})
    return [{"gt": gt_dict(cluster.prims.centers, cluster.prims.radii, cluster.prims.rotations, cluster.kinds),
             "views": records}]


def _pool_map(fn, tasks: list, workers: int, desc: str):
    if workers <= 1:
        for t in tqdm(tasks, desc=desc, unit="scene", file=sys.stderr):
            yield fn(t)
        return
    with Pool(workers) as pool:
        yield from tqdm(pool.imap(fn, tasks, chunksize=1), total=len(tasks), desc=desc, unit="scene", file=sys.stderr)


def generate_2d_split(out_dir: str | Path, split: str, n_images: int, seed: int, views_per_scene: int = 4,
                      workers: int = 1, opts: RenderOptions = RenderOptions()) -> dict:
    """Render ``n_images`` views (``views_per_scene`` per scene) into ``out_dir`` as a COCO+ellipse set."""
    out_dir = Path(out_dir)
    size = opts.image_size
    tasks, first = [], 0
    for s in range(math.ceil(n_images / views_per_scene)):
        n_v = min(views_per_scene, n_images - first)
        tasks.append((str(out_dir), split, seed, s, first, n_v, opts))
        first += n_v
    coco = CocoBuilder(f"fruit scenes ({split}), seed {seed}{_look_suffix(opts)}")
    scenes = []
    for (result,) in _pool_map(_render_2d_scene, tasks, workers, f"fruit {split}"):
        views = []
        for rec in result["views"]:
            anns = rec.pop("annotations")
            coco.add_image(rec["file_name"], size, size, anns, scene=rec["scene"], view=rec["view"])
            views.append(rec)
        scenes.append({"scene": len(scenes), "ellipsoids": result["gt"]["ellipsoids"], "views": views})
    atomic_write_json(out_dir / "scenes.json", {"units": "m", "width": size, "height": size, "scenes": scenes},
                      indent=None)
    coco.write(out_dir / "annotations.json")
    return coco.to_dict()


def _look_suffix(opts: RenderOptions) -> str:
    """Dataset-description suffix: empty for the default 128-px look (so its files stay as they were)."""
    parts = (([f"{opts.image_size} px"] if opts.image_size != IMAGE_SIZE else [])
             + (["domain-randomised"] if opts.domain_randomize else []))
    return "".join(f", {p}" for p in parts)


# ---------------------------------------------------------------------------------------------- 3D sets
def setting_view_spread(arc_deg: float = ARC_3D_DEG) -> tuple[tuple[float, float], float]:
    """``((arc, azimuth jitter), elevation range)`` in degrees of the 3D sets' cameras for an azimuth arc
    of ``arc_deg``: jitter ``arc/15`` and elevation ``+-min(30, arc/4)``; the default 120 deg gives the
    wide sets (+-8 deg, +-30 deg), 30-45 deg the narrow baseline of a camera moving along a row (views
    within about 30-50 deg of each other)."""
    return (float(arc_deg), float(arc_deg) / 15.0), min(30.0, float(arc_deg) / 4.0)


def _setting_scene(seed: int, index: int, n_views: int, opts: RenderOptions = RenderOptions(),
                   arc_deg: float = ARC_3D_DEG) -> tuple[FruitCluster, np.ndarray, list[np.ndarray]]:
    """Cluster, K and ``n_views`` poses of 3D setting ``index`` (primary kind cycles through KINDS), the views
    over an azimuth arc of ``arc_deg`` (:func:`setting_view_spread`)."""
    arc, elevation = setting_view_spread(arc_deg)
    return _scene(seed, "3d", index, 8, 20, n_views, opts, primary=KINDS[index % len(KINDS)], arc_deg=arc,
                  elevation_deg=elevation)


def _render_3d_setting(task: tuple) -> dict:
    """Worker: render setting ``index`` for every requested view count; writes its scene folders.

    ``view_counts`` maps a folder name (relative to ``out_root``; the setting goes in
    ``folder/setting_XX``, or straight into ``out_root/folder`` when ``flat``) to a view count.
    The cameras of every count are picked evenly (first to last) from the largest count's.
    """
    out_root, seed, index, view_counts, flat, opts, arc_deg = task
    size = opts.image_size
    n_max = max(view_counts.values())
    cluster, K, poses = _setting_scene(seed, index, n_max, opts, arc_deg)
    gt = gt_dict(cluster.prims.centers, cluster.prims.radii, cluster.prims.rotations, cluster.kinds)
    rendered: dict[int, tuple] = {}
    result = {}
    for folder, n_views in view_counts.items():
        picks = np.unique(np.round(np.linspace(0, n_max - 1, n_views)).astype(int)) if n_views > 1 else np.array([0])
        setting = Path(out_root) / folder if flat else Path(out_root) / folder / f"setting_{index:02d}"
        views, records = [], []
        for v, k in enumerate(picks):
            if k not in rendered:
                camera = Camera(K, size, size, poses[k])
                rendered[k] = render_view(cluster, camera, _scene_rng(seed, "3d", index, 1 + int(k)))
            rgb, ids, ellipses = rendered[k]
            name = f"view_{v:03d}.png"
            write_png_atomic(setting / name, rgb)
            views.append((name, poses[k]))
            records.append({"file_name": f"setting_{index:02d}/{name}", "scene": index, "view": v,
                            "annotations": _view_annotations(cluster, ids, ellipses)})
        atomic_write_json(setting / "poses.json", poses_dict(K, size, size, views), indent=1)
        atomic_write_json(setting / "gt.json", gt, indent=1)
        result[folder] = records
    return result


def write_example_scene(out_dir: str | Path, seed: int, index: int = 0, n_views: int = 4,
                        opts: RenderOptions = RenderOptions()) -> None:
    """One scene folder (``view_000.png``..., ``poses.json``, ``gt.json``) of 3D setting ``index`` in ``out_dir``."""
    out_dir = Path(out_dir)
    _render_3d_setting((str(out_dir.parent), seed, index, {out_dir.name: n_views}, True, opts, ARC_3D_DEG))


def generate_3d_sets(out_dir: str | Path, n_settings: int, view_counts: dict[str, int], seed: int, workers: int = 1,
                     opts: RenderOptions = RenderOptions(), arc_deg: float = ARC_3D_DEG) -> None:
    """Render the multi-view 3D test sets: ``view_counts`` maps a folder name to its views per setting;
    ``arc_deg``: the views' azimuth arc (:func:`setting_view_spread`)."""
    out_dir = Path(out_dir)
    size = opts.image_size
    tasks = [(str(out_dir), seed, i, view_counts, False, opts, arc_deg) for i in range(n_settings)]
    arc_note = "" if arc_deg == ARC_3D_DEG else f", views over a {arc_deg:g} deg arc"
    cocos = {folder: CocoBuilder(f"fruit 3D settings, {n} views, seed {seed}{_look_suffix(opts)}{arc_note}")
             for folder, n in view_counts.items()}
    for result in _pool_map(_render_3d_setting, tasks, workers, "fruit 3D"):
        for folder, records in result.items():
            for rec in records:
                cocos[folder].add_image(rec["file_name"], size, size, rec["annotations"], scene=rec["scene"],
                                        view=rec["view"])
    for folder, coco in cocos.items():
        coco.write(out_dir / folder / "annotations.json")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m eval generate-fruit", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--train-images", type=int, default=3040, help="views in DIR/train (0: skip the split)")
    p.add_argument("--test-images", type=int, default=505, help="views in DIR/test (0: skip the split)")
    p.add_argument("--val-images", type=int, default=200,
                   help="views in DIR/val, the validation split that training watches (0: skip the split)")
    p.add_argument("--views-per-scene", type=int, default=4, help="views rendered per cluster in the 2D sets")
    p.add_argument("--scenes-3d", type=int, default=24, help="3D settings (clusters; 0: skip the 3D sets)")
    p.add_argument("--views-3d", type=int, default=3, help="views per setting in DIR/scenes3d_<N>view (0: skip)")
    p.add_argument("--views-3d-10", type=int, default=10, help="views per setting of the second 3D set (0: skip)")
    p.add_argument("--arc-3d", type=float, default=ARC_3D_DEG,
                   help=f"azimuth arc (deg) of the 3D sets' views (default {ARC_3D_DEG:g}); 30-45 gives the narrow "
                        "baseline of a camera moving along a row (elevation +-arc/4, at most +-30)")
    p.add_argument("--only-3d", action="store_true",
                   help="write only the 3D sets (same as --train-images 0 --test-images 0 --val-images 0)")
    p.add_argument("--image-size", type=int, default=IMAGE_SIZE,
                   help="render N x N pixels (focal length x N/128, principal point (N-1)/2: the same scenes and "
                        "cameras at every size)")
    p.add_argument("--domain-randomize", action="store_true",
                   help="randomised look for training: fruit colours and textures, sun/shade/overcast light with cast "
                        "shadows, real-photo backgrounds, denser foliage (see eval/domain_randomization.py)")
    p.add_argument("--real-root", default=None,
                   help="real-photo folder for --domain-randomize backgrounds "
                        f"(train splits only; default {dr.DEFAULT_REAL_ROOT})")
    p.add_argument("--seed", type=int, default=0, help="random seed of the whole set (default 0)")
    p.add_argument("--workers", type=int, default=1, help="processes rendering in parallel (default 1)")
    p.add_argument("--example-scene", type=int, metavar="N_VIEWS", default=0,
                   help="write only one scene folder (3D setting --example-index, N_VIEWS views) into --out")
    p.add_argument("--example-index", type=int, default=0, help="which 3D setting --example-scene writes (default 0)")
    args = p.parse_args(argv)
    for name in ("train_images", "test_images", "val_images", "scenes_3d", "views_3d", "views_3d_10", "seed"):
        if getattr(args, name) < 0:
            p.error(f"--{name.replace('_', '-')} must be >= 0")
    if args.views_per_scene < 1 or args.workers < 1:
        p.error("--views-per-scene and --workers must be >= 1")
    if not 5.0 <= args.arc_3d <= 360.0:
        p.error("--arc-3d must be within 5-360 deg")
    if args.image_size < 16:
        p.error("--image-size must be >= 16")
    opts = RenderOptions(args.image_size, args.domain_randomize, args.real_root)
    out = Path(args.out)
    if args.example_scene:
        write_example_scene(out, args.seed, args.example_index, args.example_scene, opts)
        return 0
    if args.only_3d:
        args.train_images = args.test_images = args.val_images = 0
    if args.train_images:
        generate_2d_split(out / "train", "train", args.train_images, args.seed, args.views_per_scene, args.workers,
                          opts)
    if args.test_images:
        generate_2d_split(out / "test", "test", args.test_images, args.seed, args.views_per_scene, args.workers, opts)
    if args.val_images:
        generate_2d_split(out / "val", "val", args.val_images, args.seed, args.views_per_scene, args.workers, opts)
    view_counts = {f"scenes3d_{n}view": n for n in (args.views_3d, args.views_3d_10) if n > 0}
    if args.scenes_3d and view_counts:
        generate_3d_sets(out, args.scenes_3d, view_counts, args.seed, args.workers, opts, args.arc_3d)
    return 0


if __name__ == "__main__":
    sys.exit(main())
