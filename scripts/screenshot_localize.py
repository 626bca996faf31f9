"""Run ``localize`` on a scene and take a headless screenshot of its Rerun recording.

Usage::

    .venv/bin/python scripts/screenshot_localize.py [--scene examples/orchard_scene] [--detections DETS.json]
        [--out results/screenshot_localize.png] [--window-size 1280x800]

Without ``--detections`` (and while no detector weights are shipped) the
detections are simulated from the scene's ``gt.json``: exact projections with
1 px noise, no ``object_id``. The viewer needs a Vulkan driver; on Debian
``apt-get install -y mesa-vulkan-drivers`` gives the CPU one (llvmpipe). Runs::

    localize --views SCENE --poses SCENE/poses.json --detections DETS --gt SCENE/gt.json --out TMP
    rerun --headless --screenshot-to OUT --window-size 1280x800 TMP/recording.rrd
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fusion.localize import main as localize_main  # noqa: E402
from quadric_slam.scene_io import load_ellipsoids, load_poses, save_detections  # noqa: E402
from scripts.eval_fusion import simulate_detections  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scene", default=str(ROOT / "examples" / "orchard_scene"))
    p.add_argument("--detections")
    p.add_argument("--out", default=str(ROOT / "results" / "screenshot_localize.png"))
    p.add_argument("--window-size", default="1280x800")
    p.add_argument("--keep", help="keep the localize output in this folder")
    args = p.parse_args(argv)
    scene = Path(args.scene)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(args.keep) if args.keep else Path(tmp) / "out"
        dets = args.detections
        if dets is None:
            cams = load_poses(scene / "poses.json", scene)
            gt = [r.ellipsoid for r in load_ellipsoids(scene / "gt.json")]
            simulated, _ = simulate_detections(cams, gt, np.random.default_rng(0), noise_px=1.0)
            dets = str(Path(tmp) / "detections.json")
            save_detections(dets, simulated)
        rc = localize_main(["--views", str(scene), "--poses", str(scene / "poses.json"), "--detections", dets,
                            "--gt", str(scene / "gt.json"), "--out", str(work), "--quiet"])
        if rc != 0:
            return rc
        rerun = Path(sys.executable).with_name("rerun")
        cmd = [str(rerun), "--headless", "--screenshot-to", str(args.out), "--window-size", args.window_size,
               str(work / "recording.rrd")]
        print(" ".join(cmd))
        return subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, timeout=600).returncode


if __name__ == "__main__":
    sys.exit(main())
