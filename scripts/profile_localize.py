"""Where the time of ``localize --detections`` goes: a profile of the pipeline by phase.

Usage::

    .venv/bin/python scripts/profile_localize.py [--size 1000x20] [--timer cpu|wall]
        [--out results/profile_localize_1000x20.md]

Runs :func:`fusion.pipeline.localize_detections` once in-process on the benchmark's scene
(``eval/fusion_scenes.py``: a touching cluster, 640 x 480 views, exact ellipses plus 0.5 px
noise, no ``object_id``) under ``cProfile`` and reports the cumulative time of each phase: the sphere
association (pair tests, verification of the sphere hypotheses, greedy selection, per-view
re-assignment), the full-ellipsoid track verification, the closed-form initialisation, the GTSAM
refinement (Levenberg-Marquardt, of which the Python ellipse factors' own evaluations) and the
marginal covariances. Profiling slows Python code (not GTSAM's C++) by roughly 1.5x, so the
shares, not the absolute times, are the figure; ``scripts/bench_localize.py`` times the command itself.
``--timer cpu`` (default) counts this process's CPU time, which other processes on a shared machine
disturb less than wall time.
"""
from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

from fusion.pipeline import localize_detections
from quadric_slam.scene_io import atomic_write_text
from eval.fusion_scenes import make_scene

#: phase -> (file suffix, function name) whose cumulative time is the phase's
PHASES = {
    "association (all: sphere steps + verification)": ("fusion/association.py", "associate"),
    "  pair tests + sphere hypotheses (per view pair, vectorised)": ("fusion/association.py", "_pair_hypotheses"),
    "  hypotheses projected into every view + k-d tree candidates": ("fusion/association.py", "_verify"),
    "    of which the sphere projections (C* = P Q* P^T, validity rule)": ("fusion/association.py", "sphere_images"),
    "    of which the k-d tree queries (bounded per octave of image size)": ("fusion/association.py", "_bounded_query"),
    "  greedy selection (inverted index, incremental re-evaluation)": ("fusion/association.py", "_greedy_accept"),
    "  per-view Hungarian re-assignment": ("fusion/association.py", "reassign_per_view"),
    "  full-ellipsoid verification": ("fusion/verification.py", "verify"),
    "    of which the first fits of all tracks (batched per view count)": ("fusion/verification.py", "fit_all"),
    "closed-form solves, batched (the verification's first fits)": ("fusion/initialization.py",
                                                                    "initialize_ellipsoids_common"),
    "closed-form solves, one track each (repairs, merges, tracks off the common path)": ("fusion/initialization.py",
                                                                                         "initialize_ellipsoid"),
    "GTSAM refinement (all)": ("quadric_slam/graph.py", "refine_ellipsoids"),
    "  building the graph (object factors)": ("quadric_slam/graph.py", "_object_factors"),
    "  Levenberg-Marquardt (C++ and the Python factors)": ("~", "<built-in method gtsam.gtsam.optimize>"),
    "    factor callbacks (one per object and evaluation)": ("quadric_slam/quadric_factor.py", "error"),
    "    of which vectorised evaluations (one per 32-object batch and pass)": ("quadric_slam/quadric_factor.py",
                                                                              "_evaluate"),
    "  marginal covariances": ("quadric_slam/graph.py", "_covariances"),
    "  final reprojection RMS": ("quadric_slam/graph.py", "_reprojection_rms"),
}


def phase_times(stats: pstats.Stats) -> dict[str, tuple[float, int]]:
    """Cumulative seconds and call count per phase (summed over matching functions)."""
    out = {}
    for phase, (suffix, name) in PHASES.items():
        total, calls = 0.0, 0
        for (file, _line, func), (_cc, nc, _tt, ct, _callers) in stats.stats.items():
            if func == name and (file.endswith(suffix) or suffix == "~"):
                total += ct
                calls += nc
        out[phase] = (total, calls)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--size", default="1000x20", help="OBJECTSxVIEWS")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="Markdown file to write (default: print only)")
    p.add_argument("--timer", choices=("cpu", "wall"), default="cpu",
                   help="what the profile counts: this process's CPU time (default; less sensitive to other "
                        "processes) or wall time")
    args = p.parse_args(argv)
    n_obj, n_views = (int(x) for x in args.size.lower().split("x"))
    scene = make_scene(args.seed, n_objects=n_obj, n_views=n_views, width=640, height=480, noise_px=0.5)
    dets = scene.detections()
    n_det = sum(len(d) for d in dets.values())
    prof = cProfile.Profile(time.process_time if args.timer == "cpu" else time.perf_counter)
    load_before = os.getloadavg()[0]
    t0, c0 = time.perf_counter(), time.process_time()
    prof.enable()
    res = localize_detections(scene.cameras, dets)
    prof.disable()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    total = cpu if args.timer == "cpu" else wall
    times = phase_times(pstats.Stats(prof))
    lines = [f"# Profile of the pipeline, {args.size} ({n_det} detections)", "",
             f"Command: `.venv/bin/python scripts/profile_localize.py --size {args.size} --timer {args.timer}`", "",
             f"Profiled pipeline: {wall:.1f} s wall, {cpu:.1f} s CPU (cProfile on, counting {args.timer} time; found "
             f"{len(res.objects)} / {n_obj}); {os.cpu_count()} cores, 1-minute load average {load_before:.1f} before, "
             f"{os.getloadavg()[0]:.1f} after (other processes share the CPU).", "",
             f"| phase | seconds ({args.timer}, profiled) | share | calls |", "|---|---|---|---|"]
    for phase, (sec, calls) in times.items():
        lines.append(f"| {phase} | {sec:.2f} | {100 * sec / total:.0f} % | {calls} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        atomic_write_text(Path(args.out), text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
