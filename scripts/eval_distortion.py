"""A distorted-camera scene localized after undistortion, against the same scene taken through a pinhole.

Takes a scene folder (default: the shipped example, examples/orchard_scene), bends its images through
an OpenCV lens (``--dist k1 k2 p1 p2``), writes them with a COLMAP text model (OPENCV camera) and runs
``localize`` with the default detector three times: on the pinhole scene (poses.json), on the distorted
scene with its COLMAP model (undistorted before detection), and on the distorted images with the lens
ignored (a PINHOLE model), the error that undistortion removes. Prints one table row per run.

    python scripts/eval_distortion.py [--scene examples/orchard_scene] [--out runs/distortion]
"""
from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import cv2
import numpy as np

from fusion.localize import main as localize
from detector.image_io import distort_image
from quadric_slam.camera import Camera
from quadric_slam.colmap_io import save_colmap_text
from quadric_slam.scene_io import load_poses


def distorted_scene(scene: Path, out: Path, dist: np.ndarray) -> tuple[Path, Path]:
    """``out/`` with the distorted images, ``out/sparse`` (OPENCV) and ``out/sparse_ignored`` (PINHOLE)."""
    cams = load_poses(scene / "poses.json", scene)
    out.mkdir(parents=True, exist_ok=True)
    lens = {n: Camera(c.K, c.width, c.height, c.camera_to_world, dist) for n, c in cams.items()}
    for n, c in lens.items():
        img = cv2.imread(str(scene / n), cv2.IMREAD_COLOR)
        cv2.imwrite(str(out / n), distort_image(img, c))
    save_colmap_text(out / "sparse", lens)
    save_colmap_text(out / "sparse_ignored", cams)
    return out / "sparse", out / "sparse_ignored"


def run(views: Path, poses: Path, gt: Path, out: Path, scale_args: list[str]) -> dict:
    code = localize(["--views", str(views), "--poses", str(poses), "--gt", str(gt), "--out", str(out), "--quiet",
                     *scale_args])
    if code != 0:
        raise SystemExit(f"localize failed on {poses} (exit {code})")
    return json.loads((out / "report.json").read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="examples/orchard_scene")
    ap.add_argument("--out", default="runs/distortion")
    ap.add_argument("--dist", type=float, nargs=4, default=[-0.25, 0.08, 0.001, -0.001],
                    metavar=("K1", "K2", "P1", "P2"))
    args = ap.parse_args()
    scene, out = Path(args.scene), Path(args.out)
    if out.exists():
        shutil.rmtree(out)
    sparse, ignored = distorted_scene(scene, out / "scene", np.array(args.dist))
    cams = load_poses(scene / "poses.json", scene)
    a, b = list(cams)[:2]
    known = ["--known-distance", a, b, repr(float(np.linalg.norm(cams[a].center - cams[b].center)))]
    rows = [("pinhole images, poses.json", run(scene, scene / "poses.json", scene / "gt.json", out / "pinhole", [])),
            ("distorted, COLMAP OPENCV (undistorted)",
             run(out / "scene", sparse, scene / "gt.json", out / "undistorted", known)),
            ("distorted, lens ignored (PINHOLE)",
             run(out / "scene", ignored, scene / "gt.json", out / "ignored", known))]
    print(f"lens k1 k2 p1 p2 = {args.dist}")
    print("| run | fruit found | false | position (cm) | size (%) |")
    print("|---|---|---|---|---|")
    for name, r in rows:
        m = r["mean"]
        print(f"| {name} | {r['n_matched']} of {r['n_ground_truth']} | {len(r['false_objects'])} | "
              f"{m['position_error_cm']:.2f} | {m['size_error_percent']:.1f} |")


if __name__ == "__main__":
    main()
