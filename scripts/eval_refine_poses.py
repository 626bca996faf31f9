"""Measure ``--refine-poses`` against fixed poses when the camera poses are noisy.

Usage::

    .venv/bin/python scripts/eval_refine_poses.py [--scenes 5] [--trans-noise 0.01] [--rot-noise-deg 0.5]
                                                  [--out results/fusion/refine_poses]

Each scene (``eval/fusion_scenes.py``) is run twice through
:func:`fusion.pipeline.localize_detections` with the same detections (no ``object_id``) and the
same perturbed poses: every view's ``camera_to_world`` is moved by a random translation of
``--trans-noise`` m and a random rotation of ``--rot-noise-deg`` degrees (fixed lengths, random
directions, applied in the camera frame). Once with the poses fixed, once with ``refine_poses``
(one joint graph, each pose with a prior at its noisy value, sigmas 0.01 rad / 0.01 m). Reported:
the objects' mean position / size / rotation errors against ground truth, the objects found, and
the cameras' mean translation (mm) and rotation (deg) errors against the true poses, before and
after refinement. Sets: 40 touching objects seen from 10 views around them (640 x 480) and touching
fruit clusters seen from 10 views in a 30-45 degree cone (128 x 128), each with exact ellipses and
with 1 px noise. Prints the table and writes it (Markdown and JSON) to ``--out``.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]

from fusion.pipeline import localize_detections
from fusion.report import build_report
from quadric_slam.camera import Camera
from quadric_slam.scene_io import atomic_write_json, atomic_write_text
from eval.fusion_scenes import make_scene


def perturb_pose(c2w: np.ndarray, rng: np.random.Generator, trans_m: float, rot_deg: float) -> np.ndarray:
    """``camera_to_world`` moved by ``trans_m`` m and rotated by ``rot_deg`` degrees (random directions, camera
    frame)."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    step = rng.normal(size=3)
    step *= trans_m / np.linalg.norm(step)
    delta = np.eye(4)
    delta[:3, :3] = Rotation.from_rotvec(np.radians(rot_deg) * axis).as_matrix()
    delta[:3, 3] = step
    return c2w @ delta


def pose_errors(true: dict[str, Camera], est: dict[str, np.ndarray]) -> tuple[float, float]:
    """Mean camera translation error (mm) and rotation error (deg) of ``est`` (name -> camera_to_world)."""
    t, r = [], []
    for name, cam in true.items():
        m = np.asarray(est[name], float)
        t.append(1000.0 * np.linalg.norm(m[:3, 3] - cam.camera_to_world[:3, 3]))
        rel = cam.camera_to_world[:3, :3].T @ m[:3, :3]
        r.append(np.degrees(np.arccos(np.clip((np.trace(rel) - 1.0) / 2.0, -1.0, 1.0))))
    return float(np.mean(t)), float(np.mean(r))


def scene_set(kind: str, n: int, n_views: int, noise_px: float):
    """Scenes of one set: ``'ring'`` (40 touching objects around, 640 x 480) or ``'narrow'`` (fruit, 30-45 deg cone)."""
    for i in range(n):
        if kind == "ring":
            yield make_scene(7000 + i, n_objects=40, n_views=n_views, width=640, height=480, noise_px=noise_px)
        else:
            cone = float(np.random.default_rng(7100 + i).uniform(30.0, 45.0))
            yield make_scene(7100 + i, n_objects=14, n_views=n_views, width=128, height=128, cone_deg=cone, fruit=True,
                             noise_px=noise_px)


def run_set(kind: str, n: int, noise_px: float, trans_m: float, rot_deg: float, seed: int) -> list[dict]:
    rows = {False: [], True: []}
    rng = np.random.default_rng(seed)
    for scene in scene_set(kind, n, 10, noise_px):
        noisy = {name: Camera(c.K, c.width, c.height, perturb_pose(c.camera_to_world, rng, trans_m, rot_deg))
                 for name, c in scene.cameras.items()}
        dets = scene.detections()
        before = pose_errors(scene.cameras, {k: c.camera_to_world for k, c in noisy.items()})
        for refine in (False, True):
            t0 = time.perf_counter()
            res = localize_detections(noisy, dets, refine_poses=refine, compute_covariance=False)
            dt = time.perf_counter() - t0
            rep = build_report([o.ellipsoid for o in res.objects], [o.id for o in res.objects], scene.ellipsoids,
                               list(range(len(scene.ellipsoids))), None)
            objs = rep["objects"]
            rot = [o["rotation_error_deg"] for o in objs if o["rotation_error_deg"] is not None]
            rows[refine].append({
                "found": rep["n_matched"], "gt": rep["n_ground_truth"],
                "position_mm": 10.0 * float(np.mean([o["position_error_cm"] for o in objs])),
                "size_percent": float(np.mean([o["size_error_percent"] for o in objs])),
                "rotation_deg": float(np.mean(rot)) if rot else float("nan"),
                "poses_before": before, "poses_after": pose_errors(scene.cameras, res.camera_to_world), "seconds": dt})
    out = []
    for refine, rs in rows.items():
        out.append({
            "set": f"{kind}, {'exact' if noise_px == 0 else f'{noise_px:g} px'} ellipses", "refine_poses": refine,
            "scenes": len(rs), "found": sum(r["found"] for r in rs), "gt": sum(r["gt"] for r in rs),
            "position_mm": float(np.mean([r["position_mm"] for r in rs])),
            "size_percent": float(np.mean([r["size_percent"] for r in rs])),
            "rotation_deg": float(np.nanmean([r["rotation_deg"] for r in rs])),
            "camera_translation_mm_before": float(np.mean([r["poses_before"][0] for r in rs])),
            "camera_rotation_deg_before": float(np.mean([r["poses_before"][1] for r in rs])),
            "camera_translation_mm_after": float(np.mean([r["poses_after"][0] for r in rs])),
            "camera_rotation_deg_after": float(np.mean([r["poses_after"][1] for r in rs])),
            "seconds_per_scene": float(np.mean([r["seconds"] for r in rs]))})
    return out


def markdown(rows: list[dict], command: str, trans_m: float, rot_deg: float) -> str:
    lines = ["# `--refine-poses` with noisy camera poses", "", f"Command: `{command}`", "",
             f"Every view's pose moved by {1000 * trans_m:g} mm and rotated by {rot_deg:g} deg (random directions); "
             "the same detections and noisy poses for both runs; 10 views per scene.", "",
             "| set | poses | found / GT | position (mm) | size (%) | rotation (deg) "
             "| camera error before (mm / deg) | camera error after (mm / deg) | s / scene |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['set']} | {'refined' if r['refine_poses'] else 'fixed'} | {r['found']} / {r['gt']} | "
                     f"{r['position_mm']:.3f} | {r['size_percent']:.3f} | {r['rotation_deg']:.2f} | "
                     f"{r['camera_translation_mm_before']:.2f} / {r['camera_rotation_deg_before']:.3f} | "
                     f"{r['camera_translation_mm_after']:.2f} / {r['camera_rotation_deg_after']:.3f} | "
                     f"{r['seconds_per_scene']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scenes", type=int, default=5)
    p.add_argument("--trans-noise", type=float, default=0.01, help="camera translation noise per view, metres")
    p.add_argument("--rot-noise-deg", type=float, default=0.5, help="camera rotation noise per view, degrees")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=str(ROOT / "results" / "fusion" / "refine_poses"))
    args = p.parse_args(argv)
    rows = []
    for kind in ("ring", "narrow"):
        for noise in (0.0, 1.0):
            rows += run_set(kind, args.scenes, noise, args.trans_noise, args.rot_noise_deg, args.seed)
            for r in rows[-2:]:
                print(f"{r['set']}, {'refined' if r['refine_poses'] else 'fixed'} poses: found {r['found']}/{r['gt']}, "
                      f"position {r['position_mm']:.3f} mm, size {r['size_percent']:.3f} %, "
                      f"rotation {r['rotation_deg']:.2f} deg, "
                      f"cameras {r['camera_translation_mm_before']:.2f} -> {r['camera_translation_mm_after']:.2f} mm, "
                      f"{r['camera_rotation_deg_before']:.3f} -> {r['camera_rotation_deg_after']:.3f} deg", flush=True)
    command = ".venv/bin/python scripts/eval_refine_poses.py " + " ".join(sys.argv[1:] if argv is None else argv)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out.with_suffix(".json"), {"rows": rows})
    atomic_write_text(out.with_suffix(".md"), markdown(rows, command.strip(), args.trans_noise, args.rot_noise_deg))
    print(f"wrote {out.with_suffix('.md')} and {out.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
