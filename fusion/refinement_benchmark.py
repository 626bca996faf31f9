"""Timing of the closed-form initialisation and the GTSAM refinement on a synthetic scene.

``python -m fusion.refinement_benchmark [--objects 50] [--views 10] [--noise 1.0] [--seed 0] [--refine-poses]``
prints one JSON object: the time per factor linearisation (microseconds, best of several runs, with
fixed and with variable camera poses), the time of the whole initialisation, of Levenberg-Marquardt and
of the marginal covariances, the iteration count and the median / max centre errors (metres) before
and after refinement. The scene: ``objects`` ellipsoids (radii 2-4 cm) on a 12 cm grid, ``views``
1280x960 cameras 0.3-1.5 m beyond the cluster's edge, exact ellipses plus Gaussian noise.
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import gtsam
import numpy as np
from scipy.spatial.transform import Rotation

from quadric_slam.camera import Camera, look_at
from quadric_slam.ellipse import normalize_ellipses
from quadric_slam.ellipsoid import Ellipsoid
from quadric_slam.errors import GeometryError
from quadric_slam.graph import EllipseObservation, refine_ellipsoids
from quadric_slam.quadric_factor import make_noise_model, make_quadric_factor

from .initialization import initialize_ellipsoid


def synthetic_scene(seed: int, n_objects: int, n_views: int, noise_px: float):
    rng = np.random.default_rng(seed)
    side = int(np.ceil(n_objects ** (1 / 3)))
    idx = np.stack(np.meshgrid(*[np.arange(side)] * 3, indexing="ij"), -1).reshape(-1, 3)[:n_objects]
    centers = (idx - idx.mean(axis=0)) * 0.12 + rng.uniform(-0.01, 0.01, size=(n_objects, 3))
    objects = [Ellipsoid(c, rng.uniform(0.02, 0.04, 3),
                         Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix())
               for c in centers]
    extent = float(np.max(np.linalg.norm(centers, axis=1))) + 0.04
    k = np.array([[1100.0, 0.0, 639.5], [0.0, 1100.0, 479.5], [0.0, 0.0, 1.0]])
    cameras = {}
    for v in range(n_views):
        az = 2 * np.pi * v / n_views + rng.uniform(-0.2, 0.2)
        el = np.radians(rng.uniform(-20, 50))
        d = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        cameras[f"view_{v:03d}.png"] = Camera(k, 1280, 960, look_at(d * (extent + rng.uniform(0.3, 1.5)), np.zeros(3)))
    observations = []
    for o in objects:
        obs = []
        for name, cam in cameras.items():
            try:
                e = o.project(cam)
            except GeometryError:
                continue
            if not (0 <= e[0] < cam.width and 0 <= e[1] < cam.height):
                continue
            e = e.copy()
            e[:4] += rng.normal(scale=noise_px, size=4)
            e[2:4] = np.maximum(e[2:4], 1.0)
            e[4] += rng.normal() * noise_px / e[2]
            obs.append(EllipseObservation(name, normalize_ellipses(e), None))
        observations.append(obs)
    return objects, cameras, observations


def _linearisation_us(objects, cameras, observations, repeats: int = 2000) -> dict[str, float]:
    o, obs = objects[0], observations[0][0]
    cam = cameras[obs.view]
    values = gtsam.Values()
    values.insert(1, gtsam.Pose3(gtsam.Rot3(o.rotation), o.center))
    values.insert(2, np.log(o.radii))
    values.insert(3, gtsam.Pose3(cam.camera_to_world))
    noise = make_noise_model(np.ones(5), "huber", 1.345)
    out = {}
    for label, key in (("fixed_camera", None), ("camera_variable", 3)):
        f = make_quadric_factor(1, 2, cam, obs.ellipse, noise, camera_pose_key=key)
        best_lin = best_err = float("inf")
        for _ in range(5):
            t = time.perf_counter()
            for _ in range(repeats):
                f.linearize(values)
            best_lin = min(best_lin, (time.perf_counter() - t) / repeats)
            t = time.perf_counter()
            for _ in range(repeats):
                f.error(values)
            best_err = min(best_err, (time.perf_counter() - t) / repeats)
        out[f"linearize_us_{label}"] = round(best_lin * 1e6, 1)
        out[f"error_us_{label}"] = round(best_err * 1e6, 1)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m fusion.refinement_benchmark", description=__doc__.split("\n")[0])
    ap.add_argument("--objects", type=int, default=50)
    ap.add_argument("--views", type=int, default=10)
    ap.add_argument("--noise", type=float, default=1.0, help="pixel noise (1 sigma)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--refine-poses", action="store_true")
    args = ap.parse_args(argv)

    objects, cameras, observations = synthetic_scene(args.seed, args.objects, args.views, args.noise)
    report: dict[str, object] = {"objects": args.objects, "views": args.views, "noise_px": args.noise,
                                 "detections": sum(len(o) for o in observations)}
    report.update(_linearisation_us(objects, cameras, observations))

    t = time.perf_counter()
    initial = [initialize_ellipsoid([cameras[o.view] for o in obs], np.stack([o.ellipse for o in obs]))
               for obs in observations]
    report["init_s"] = round(time.perf_counter() - t, 4)

    t = time.perf_counter()
    res = refine_ellipsoids(initial, observations, cameras, refine_poses=args.refine_poses, compute_covariance=False)
    report["optimise_s"] = round(time.perf_counter() - t, 3)
    t = time.perf_counter()
    res_cov = refine_ellipsoids(initial, observations, cameras, refine_poses=args.refine_poses, compute_covariance=True)
    report["optimise_plus_covariance_s"] = round(time.perf_counter() - t, 3)
    report["covariances_computed"] = sum(c is not None for c in res_cov.covariances)
    report["iterations"] = res.iterations
    report["initial_error"], report["final_error"] = round(res.initial_error, 3), round(res.final_error, 3)
    err0 = [float(np.linalg.norm(a.center - b.center)) for a, b in zip(initial, objects)]
    err1 = [float(np.linalg.norm(a.center - b.center)) for a, b in zip(res.ellipsoids, objects)]
    report["center_error_init_m"] = {"median": round(float(np.median(err0)), 6), "max": round(max(err0), 6)}
    report["center_error_refined_m"] = {"median": round(float(np.median(err1)), 6), "max": round(max(err1), 6)}
    report["reprojection_rms_px_median"] = round(float(np.median(res.reprojection_rms_px)), 3)
    json.dump(report, sys.stdout, indent=1)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
