"""Benchmark ``localize --detections``: wall time and peak memory against scene size.

Usage::

    .venv/bin/python scripts/bench_localize.py [--sizes 10x3,50x10,200x20,1000x20] [--out results/bench_localize.md]

Each size ``OBJECTSxVIEWS`` is a synthetic scene from ``eval/fusion_scenes.py``
(a touching cluster, 640 x 480 cameras, exact ellipses plus 0.5 px noise, blank
images). ``localize`` runs in a fresh subprocess per scene; its peak resident
memory is that child's ``ru_maxrss`` (``os.wait4``), its time the child's wall
time, and the pipeline time (association + initialisation + GTSAM, without
imports and file I/O) is what ``localize`` itself reports on stderr.
Results go to a Markdown table and a JSON file beside it.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

from quadric_slam.scene_io import atomic_write_json, atomic_write_text
from eval.fusion_scenes import make_scene, write_scene


def run_one(n_objects: int, n_views: int, seed: int, work: Path) -> dict:
    scene = make_scene(seed, n_objects=n_objects, n_views=n_views, width=640, height=480, noise_px=0.5)
    folder = write_scene(scene, work / f"s{n_objects}x{n_views}", images="blank")
    n_det = sum(len(e) for e in scene.ellipses.values())
    cmd = [sys.executable, "-m", "fusion.localize", "--views", str(folder), "--poses", str(folder / "poses.json"),
           "--detections", str(folder / "detections.json"), "--gt", str(folder / "gt.json"),
           "--out", str(folder / "out")]
    log = work / f"localize_{n_objects}x{n_views}.log"
    load_before = os.getloadavg()[0]
    t0 = time.perf_counter()
    with open(log, "w") as f:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT)
        _, status, usage = os.wait4(proc.pid, 0)  # reap it ourselves: the rusage is this child's alone
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    err = log.read_text()
    if proc.returncode != 0:
        raise RuntimeError(f"localize failed on {n_objects}x{n_views}:\n{err[-2000:]}")
    m = re.search(r"objects from \d+ detections in \d+ views \(pipeline ([\d.]+) s, with outputs ([\d.]+) s\)", err)
    report = json.loads((folder / "out" / "report.json").read_text())
    return {"objects": n_objects, "views": n_views, "detections": n_det, "wall_s": wall,
            "cpu_s": usage.ru_utime + usage.ru_stime, "load_before": load_before, "load_after": os.getloadavg()[0],
            "pipeline_s": float(m.group(1)) if m else None, "with_outputs_s": float(m.group(2)) if m else None,
            "peak_rss_mb": usage.ru_maxrss / 1024.0,
            "found": report["n_matched"], "mean_position_error_cm": report["mean"]["position_error_cm"]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sizes", default="10x3,50x10,200x20,1000x20")
    p.add_argument("--out", default=str(ROOT / "results" / "bench_localize.md"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeat", type=int, default=2,
                   help="runs per size; the fastest is reported (the machine is shared)")
    p.add_argument("--format-only", help="rewrite the table from an earlier run's JSON (no runs)")
    args = p.parse_args(argv)
    rows = []
    if args.format_only:
        rows = json.loads(Path(args.format_only).read_text())["rows"]
    else:
        with tempfile.TemporaryDirectory() as tmp:
            for size in args.sizes.split(","):
                n_obj, n_views = (int(x) for x in size.lower().split("x"))
                tries = [run_one(n_obj, n_views, args.seed, Path(tmp)) for _ in range(args.repeat)]
                row = min(tries, key=lambda r: r["pipeline_s"] if r["pipeline_s"] is not None else r["wall_s"])
                row["repeats"] = len(tries)
                row["peak_rss_mb"] = max(r["peak_rss_mb"] for r in tries)
                rows.append(row)
                print(json.dumps(row), flush=True)
    lines = ["# `localize --detections`: time and memory against scene size", "",
             f"Machine: shared {os.cpu_count()}-core CPU. Synthetic scenes (eval/fusion_scenes.py: touching cluster, "
             "640x480 views, exact ellipses + 0.5 px noise, blank images), one fresh `localize` process each, "
             "with `--gt` (report) and the Rerun recording and mesh written. Wall = the whole process (Python start-up "
             "and imports included, about 2-3 s); pipeline = association + initialisation + GTSAM refinement with "
             "covariances, as `localize` reports it (pipeline + outputs adds writing the JSON files, the mesh and the "
             "Rerun recording); CPU = the child's user + system time (`ru_utime + ru_stime`: less sensitive to other "
             "processes than wall time, not insensitive); load = the 1-minute load average before / after the run "
             "(2 cores: above 2 means the runs wait for a core); peak RSS = the child's `ru_maxrss`. "
             "Each size runs `--repeat` times and the fastest run is listed (other engineers share the CPU, so single "
             "runs vary by up to 4x).", "",
             "Command: `.venv/bin/python scripts/bench_localize.py --sizes " + args.sizes
             + f" --repeat {args.repeat}`", "",
             "| objects x views | detections | wall (s) | CPU (s) | load | pipeline (s) | pipeline + outputs (s) "
             "| pipeline ms / detection | peak RSS (MB) | found / GT | mean position error (cm) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        per = 1000.0 * r["pipeline_s"] / r["detections"] if r["pipeline_s"] is not None else float("nan")
        cpu = f"{r['cpu_s']:.1f}" if "cpu_s" in r else "-"
        load = f"{r['load_before']:.1f} / {r['load_after']:.1f}" if "load_before" in r else "-"
        lines.append(f"| {r['objects']}x{r['views']} | {r['detections']} | {r['wall_s']:.1f} | {cpu} | {load} | "
                     f"{r['pipeline_s']:.2f} | {r['with_outputs_s']:.2f} | "
                     f"{per:.2f} | {r['peak_rss_mb']:.0f} | {r['found']} / {r['objects']} | "
                     f"{r['mean_position_error_cm']:.3f} |")
    steps = [f"{a['objects']}x{a['views']} -> {b['objects']}x{b['views']}: "
             f"detections x{b['detections'] / a['detections']:.1f}, "
             f"pipeline time x{b['pipeline_s'] / a['pipeline_s']:.1f}"
             for a, b in zip(rows, rows[1:]) if a["pipeline_s"] and b["pipeline_s"]]
    if steps:
        lines += ["", "Growth between consecutive sizes: " + "; ".join(steps) + "."]
    text = "\n".join(lines) + "\n"
    atomic_write_text(args.out, text)
    atomic_write_json(Path(args.out).with_suffix(".json"), {"rows": rows})
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
