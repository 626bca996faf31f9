"""Run ``localize`` on a scene and take a headless screenshot of its Rerun recording.

Usage::

    .venv/bin/python scripts/screenshot_localize.py [--scene examples/orchard_scene] [--detections DETS.json]
        [--out results/viewer/localize_viewer.png] [--window-size 1280x800] [--keep DIR]

Without ``--detections`` the shipped Ellipse R-CNN weights detect the fruit (as ``make demo``). The
viewer needs a Vulkan driver; on Debian ``apt-get install -y mesa-vulkan-drivers`` gives the CPU one
(llvmpipe). Runs::

    localize --views SCENE --poses SCENE/poses.json [--detections DETS] --gt SCENE/gt.json --out TMP
    rerun --headless --screenshot-to OUT --window-size 1280x800 TMP/recording.rrd
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

from fusion.localize import main as localize_main  # noqa: E402
from fusion.viewer import rerun_binary  # noqa: E402


def localize_args(scene: Path, detections: str | None, out: Path) -> list[str]:
    """The ``localize`` command line for ``scene`` (its gt.json too, when there is one)."""
    args = ["--views", str(scene), "--poses", str(scene / "poses.json"), "--out", str(out), "--quiet"]
    if detections:
        args += ["--detections", detections]
    if (scene / "gt.json").is_file():
        args += ["--gt", str(scene / "gt.json")]
    return args


def screenshot(rrd: Path, png: Path, window_size: str) -> int:
    """``rerun --headless --screenshot-to png`` of the recording; prints the viewer's last lines on failure."""
    exe = rerun_binary()
    if exe is None:
        print("the Rerun viewer executable was not found", file=sys.stderr)
        return 1
    png.parent.mkdir(parents=True, exist_ok=True)
    cmd = [exe, "--headless", "--screenshot-to", str(png), "--window-size", window_size, str(rrd)]
    print(" ".join(cmd))
    done = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, timeout=600)
    if done.returncode != 0 or not png.is_file():
        print("\n".join(done.stderr.splitlines()[-5:]), file=sys.stderr)
        return done.returncode or 1
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scene", default=str(ROOT / "examples" / "orchard_scene"))
    p.add_argument("--detections", help="detections.json to use (default: run the shipped detector)")
    p.add_argument("--out", default=str(ROOT / "results" / "viewer" / "localize_viewer.png"))
    p.add_argument("--window-size", default="1280x800")
    p.add_argument("--keep", help="keep the localize output in this folder")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(args.keep) if args.keep else Path(tmp) / "out"
        rc = localize_main(localize_args(Path(args.scene), args.detections, work))
        if rc != 0:
            return rc
        return screenshot(work / "recording.rrd", Path(args.out), args.window_size)


if __name__ == "__main__":
    sys.exit(main())
