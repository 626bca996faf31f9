"""Synthetic geometric scenes for the fusion tests, the evaluation and the benchmark.

A scene is a cluster of touching ellipsoids (fruit-like: radii 2-4 cm, aspect up
to 1.5:1; or, with ``fruit=True``, the fruit kinds of :mod:`eval.fruit_scenes`
packed with zero gap) and ``look_at`` cameras 0.3-1.5 m beyond the cluster's
edge, all looking at the cluster: spread around it (``ring_cameras``) or, with
``cone_deg``, inside a narrow cone (``cone_cameras``: the narrow baseline of a
camera moving along an orchard row). Detections are the exact image ellipses of the
ellipsoids (``project_ellipsoids``), optionally with Gaussian pixel noise,
missed detections and false positives. ``write_scene`` writes a scene folder
(images, poses.json, detections.json, gt.json) with the project's writers.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from quadric_slam.camera import Camera, look_at
from quadric_slam.ellipse import normalize_ellipses
from quadric_slam.ellipsoid import Ellipsoid, project_ellipsoids
from quadric_slam.scene_io import (Detection, EllipsoidRecord, atomic_write_bytes, save_detections, save_ellipsoids,
                                   save_poses)


@dataclass
class SyntheticScene:
    """Cameras (image name -> Camera), ground truth, and per-view detections with their true object index
    (-1: false)."""

    cameras: dict[str, Camera]
    ellipsoids: list[Ellipsoid]
    ellipses: dict[str, np.ndarray] = field(default_factory=dict)
    truth: dict[str, np.ndarray] = field(default_factory=dict)
    kinds: list[str] | None = None

    def detections(self, with_object_id: bool = False) -> dict[str, list[Detection]]:
        out = {}
        for name, e in self.ellipses.items():
            t = self.truth[name]
            out[name] = [Detection(ellipse=e[k], score=1.0,
                                   object_id=int(t[k]) if with_object_id and t[k] >= 0 else None)
                         for k in range(len(e))]
        return out


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def random_cluster(rng: np.random.Generator, n_objects: int, radius_range=(0.02, 0.04), max_aspect: float = 1.5,
                   gap: float = 0.002) -> list[Ellipsoid]:
    """``n_objects`` non-overlapping ellipsoids packed into a touching cluster around the origin.

    Each new object is placed against a random member of the cluster (bounding
    spheres ``gap`` m apart) in a random direction, retrying on overlap.
    """
    objs: list[Ellipsoid] = []
    centers = np.zeros((0, 3))
    bounds = np.zeros(0)
    while len(objs) < n_objects:
        r_mean = rng.uniform(*radius_range)
        aspect = rng.uniform(1.0, max_aspect)
        radii = (r_mean * np.array([aspect ** (2 / 3), aspect ** (-1 / 3), aspect ** (-1 / 3)])
                 * rng.uniform(0.95, 1.05, 3))
        bound = radii.max()
        for _ in range(200):
            if not objs:
                c = np.zeros(3)
            else:
                k = rng.integers(len(objs))
                u = rng.normal(size=3)
                u /= np.linalg.norm(u)
                c = centers[k] + u * (bounds[k] + bound + gap)
            if len(objs) == 0 or np.all(np.linalg.norm(centers - c, axis=1) >= bounds + bound + gap * 0.99):
                break
        else:
            continue
        objs.append(Ellipsoid(c, radii, random_rotation(rng)))
        centers = np.vstack([centers, c])
        bounds = np.append(bounds, bound)
    shift = centers.mean(axis=0)
    return [Ellipsoid(o.center - shift, o.radii, o.rotation) for o in objs]


def ring_cameras(rng: np.random.Generator, ellipsoids: list[Ellipsoid], n_views: int, width: int = 320,
                 height: int = 240, distance_range=(0.3, 1.5), hfov_deg: float = 60.0,
                 elevation_deg=(-20.0, 50.0)) -> dict[str, Camera]:
    """``n_views`` cameras around the cluster (azimuths spread evenly with jitter), 0.3-1.5 m beyond its edge."""
    centers = np.stack([e.center for e in ellipsoids])
    extent = float(np.max(np.linalg.norm(centers, axis=1) + np.stack([e.radii.max() for e in ellipsoids])))
    f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2)
    k = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]])
    # keep the cluster inside the field of view: distance to the centre >= extent / sin(half the vertical fov)
    vfov_half = np.arctan(0.5 * height / f)
    min_dist = extent / np.sin(vfov_half * 0.9)
    cams = {}
    az0 = rng.uniform(0, 2 * np.pi)
    for v in range(n_views):
        az = az0 + 2 * np.pi * v / n_views + rng.uniform(-0.2, 0.2) * 2 * np.pi / n_views
        el = np.radians(rng.uniform(*elevation_deg))
        dist = max(extent + rng.uniform(*distance_range), min_dist)
        eye = dist * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        target = rng.normal(scale=0.1 * extent, size=3)
        cams[f"view_{v:03d}.png"] = Camera(k, width, height, look_at(eye, target, up=(0.0, 0.0, 1.0)))
    return cams


def fruit_cluster(rng: np.random.Generator, n_objects: int, gap: float = 0.0) -> tuple[list[Ellipsoid], list[str]]:
    """A touching cluster of ``n_objects`` fruit (kinds, radii and hanging rotations of :mod:`eval.fruit_scenes`).

    Bounding spheres are ``gap`` m apart (0: touching); returns the ellipsoids (centred at the origin) and kinds.
    """
    from eval.fruit_scenes import KINDS, sample_radii, sample_rotation

    primary = KINDS[int(rng.integers(len(KINDS)))]
    kinds = [primary if rng.random() < 0.75 else KINDS[int(rng.integers(len(KINDS)))] for _ in range(n_objects)]
    radii = [sample_radii(rng, k) for k in kinds]
    rots = [sample_rotation(rng, k) for k in kinds]
    bound = np.array([r.max() for r in radii])
    centers = np.zeros((n_objects, 3))
    for i in range(1, n_objects):
        for _ in range(500):
            k = int(rng.integers(i))
            u = rng.normal(size=3)
            u /= np.linalg.norm(u)
            c = centers[k] + u * (bound[k] + bound[i] + gap)
            if np.all(np.linalg.norm(centers[:i] - c, axis=1) >= bound[:i] + bound[i] + gap * 0.99 - 1e-9):
                break
        else:  # crowded: push the last try outward until it is clear
            while np.any(np.linalg.norm(centers[:i] - c, axis=1) < bound[:i] + bound[i] + gap * 0.99 - 1e-9):
                c = c + u * 0.25 * bound[i]
        centers[i] = c
    centers -= centers.mean(axis=0)
    return [Ellipsoid(c, r, q) for c, r, q in zip(centers, radii, rots)], kinds


def cone_cameras(rng: np.random.Generator, ellipsoids: list[Ellipsoid], n_views: int, cone_deg: float = 45.0,
                 width: int = 320, height: int = 240, fill: tuple[float, float] = (0.75, 1.05)) -> dict[str, Camera]:
    """``n_views`` cameras whose directions from the cluster centre lie in a cone of full angle ``cone_deg`` (degrees).

    The cone's axis is horizontal (random azimuth, elevation -15..15 deg); the first two views sit at
    opposite ends of one diameter and the rest uniformly inside the cone, so every pair of views
    sees the cluster within ``cone_deg`` of each other: the narrow baseline of a camera moving along
    a row. Framing as in :func:`eval.fruit_scenes.sample_cameras`: a base distance ``d0`` of 0.3-1.5 m
    beyond the cluster's edge, the focal length chosen so that the cluster's bounding radius covers
    ``fill`` (drawn) of the half-image at ``d0``, each view at ``d0`` x 0.85-1.15, roll -10..10 deg.
    """
    centers = np.stack([e.center for e in ellipsoids])
    extent = float(np.max(np.linalg.norm(centers, axis=1) + np.stack([e.radii.max() for e in ellipsoids])))
    d0 = extent + rng.uniform(0.3, max(0.3, 1.5 - extent))
    f = rng.uniform(*fill) * 0.5 * min(width, height) * d0 / extent
    k = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]])
    az, el = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(-15, 15))
    axis = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    e1 = np.cross(axis, [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    half = np.radians(cone_deg) / 2
    phi = rng.uniform(0, 2 * np.pi, n_views)
    tilt = half * np.sqrt(rng.uniform(0, 1, n_views))  # uniform over the cone's cap (small-angle)
    if n_views >= 2:
        phi[1] = phi[0] + np.pi
        tilt[:2] = half
    cams = {}
    for v in range(n_views):
        d = np.cos(tilt[v]) * axis + np.sin(tilt[v]) * (np.cos(phi[v]) * e1 + np.sin(phi[v]) * e2)
        eye = d0 * rng.uniform(0.85, 1.15) * d
        target = rng.normal(scale=0.1 * extent, size=3)
        c2w = look_at(eye, target, up=(0.0, 0.0, 1.0))
        roll = np.radians(rng.uniform(-10, 10))
        rz = np.array([[np.cos(roll), -np.sin(roll), 0.0], [np.sin(roll), np.cos(roll), 0.0], [0.0, 0.0, 1.0]])
        c2w[:3, :3] = c2w[:3, :3] @ rz
        cams[f"view_{v:03d}.png"] = Camera(k, width, height, c2w)
    return cams


def make_scene(seed: int, n_objects: int = 10, n_views: int = 3, *, noise_px: float = 0.0, miss_rate: float = 0.0,
               false_rate: float = 0.0, width: int = 320, height: int = 240, shuffle: bool = True,
               max_aspect: float = 1.5, cone_deg: float | None = None, fruit: bool = False) -> SyntheticScene:
    """A random scene with detections: exact ellipses, plus noise (px, 1 sigma on cx, cy, a, b; theta by noise/a),
    a fraction ``miss_rate`` of true detections dropped and ``false_rate`` x (true count) false ones added.

    ``cone_deg``: the views lie in a cone of this full angle (degrees, :func:`cone_cameras`) instead
    of around the cluster. ``fruit``: a touching cluster of fruit kinds (:func:`fruit_cluster`; the
    kinds are in ``scene.kinds``) instead of :func:`random_cluster`.
    A detection exists when the object's ellipse centre lies inside the image.
    """
    rng = np.random.default_rng(seed)
    kinds = None
    if fruit:
        objs, kinds = fruit_cluster(rng, n_objects)
    else:
        objs = random_cluster(rng, n_objects, max_aspect=max_aspect)
    if cone_deg is None:
        cams = ring_cameras(rng, objs, n_views, width, height)
    else:
        cams = cone_cameras(rng, objs, n_views, cone_deg, width, height)
    scene = SyntheticScene(cams, objs, kinds=kinds)
    for name, cam in cams.items():
        e = project_ellipsoids(objs, cam)
        inside = (e[:, 0] >= 0) & (e[:, 0] <= width - 1) & (e[:, 1] >= 0) & (e[:, 1] <= height - 1)
        truth = np.flatnonzero(inside)
        e = e[inside]
        if miss_rate > 0:
            keep = rng.random(len(e)) >= miss_rate
            e, truth = e[keep], truth[keep]
        if noise_px > 0:
            e = e.copy()
            e[:, :4] += rng.normal(scale=noise_px, size=(len(e), 4))
            e[:, 2:4] = np.maximum(e[:, 2:4], 0.5)
            e[:, 4] += rng.normal(size=len(e)) * noise_px / e[:, 2]
            e = normalize_ellipses(e)
        n_false = int(rng.binomial(len(e), false_rate)) if false_rate > 0 else 0
        if n_false:
            sizes = np.sqrt(e[:, 2] * e[:, 3]) if len(e) else np.array([10.0])
            s = rng.choice(sizes, n_false) * rng.uniform(0.7, 1.3, n_false)
            asp = rng.uniform(1.0, 1.5, n_false)
            fake = np.stack([rng.uniform(0, width - 1, n_false), rng.uniform(0, height - 1, n_false),
                             s * np.sqrt(asp), s / np.sqrt(asp), rng.uniform(-np.pi / 2, np.pi / 2, n_false)], axis=1)
            e = np.vstack([e, normalize_ellipses(fake)])
            truth = np.concatenate([truth, -np.ones(n_false, np.int64)])
        if shuffle:
            perm = rng.permutation(len(e))
            e, truth = e[perm], truth[perm]
        scene.ellipses[name] = e
        scene.truth[name] = truth
    return scene


def render_image(scene: SyntheticScene, name: str) -> np.ndarray:
    """A simple RGB image (H, W, 3) uint8: the objects' true ellipses filled far-to-near in pastel colours."""
    import cv2

    cam = scene.cameras[name]
    img = np.full((cam.height, cam.width, 3), 235, np.uint8)
    e = project_ellipsoids(scene.ellipsoids, cam)
    depth = np.array([cam.to_camera(o.center)[2] for o in scene.ellipsoids])
    rng = np.random.default_rng(0)
    colours = rng.integers(80, 230, size=(len(e), 3))
    for k in np.argsort(-depth):
        cx, cy, a, b, th = e[k]
        cv2.ellipse(img, ((float(cx), float(cy)), (float(2 * a), float(2 * b)), float(np.degrees(th))),
                    tuple(int(c) for c in colours[k]), -1, lineType=cv2.LINE_AA)
    return img


def write_scene(scene: SyntheticScene, folder: str | Path, *, images: str = "rendered", with_object_id: bool = False,
                write_detections: bool = True) -> Path:
    """Write ``folder/{view_XXX.png, poses.json, detections.json, gt.json}``.

    ``images``: ``"rendered"`` (filled ellipses), ``"blank"`` (a plain grey PNG) or ``"none"``.
    """
    import cv2

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for name, cam in scene.cameras.items():
        if images == "none":
            continue
        img = render_image(scene, name) if images == "rendered" else np.full((cam.height, cam.width, 3), 200, np.uint8)
        ok, buf = cv2.imencode(".png", img[:, :, ::-1])
        assert ok
        atomic_write_bytes(folder / name, buf.tobytes())
    save_poses(folder / "poses.json", scene.cameras)
    if write_detections:
        save_detections(folder / "detections.json", scene.detections(with_object_id))
    save_ellipsoids(folder / "gt.json", [EllipsoidRecord(id=i, ellipsoid=e) for i, e in enumerate(scene.ellipsoids)])
    return folder
