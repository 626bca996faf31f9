"""Where the time of ``localize --detections`` goes: a profile of the pipeline by phase.

Usage::

    .venv/bin/python scripts/profile_localize.py [--size 1000x20] [--out results/fusion/profile_1000x20.md]

Runs :func:`fusion.pipeline.localize_detections` once in-process on the benchmark's scene
(``eval/fusion_scenes.py``: a touching cluster, 640 x 480 views, exact ellipses plus 0.5 px
noise, no ``object_id``) under ``cProfile`` and reports the cumulative time of each phase: the sphere
association (pair tests, verification of the sphere hypotheses, greedy selection, per-view
re-assignment), the full-ellipsoid track verification, the closed-form initialisation, the GTSAM
refinement (Levenberg-Marquardt, of which the Python ellipse factor's own evaluations) and the
marginal covariances. Profiling slows Python code (not GTSAM's C++) by roughly 1.5x, so the
shares, not the absolute times, are the figure; ``scripts/bench_localize.py`` times the command itself.
"""
from __future__ import annotations

import argparse
import cProfile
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
    "association (all, sphere steps + verification)": ("fusion/association.py", "associate"),
    "  sphere pair tests + hypotheses + greedy (rounds)": ("fusion/association.py", "_geometric_round"),
    "  per-view Hungarian re-assignment": ("fusion/association.py", "reassign_per_view"),
    "  full-ellipsoid verification": ("fusion/verification.py", "verify"),
    "closed-form solves (the verification's fits, and tracks it did not fit)": ("fusion/initialization.py", "initialize_ellipsoid"),
    "GTSAM refinement (all)": ("quadric_slam/graph.py", "refine_ellipsoids"),
    "  Levenberg-Marquardt (C++ and the Python factors)": ("~", "<built-in method gtsam.gtsam.optimize>"),
    "  Python ellipse factor evaluations": ("quadric_slam/quadric_factor.py", "error_fixed"),
    "  marginal covariances": ("quadric_slam/graph.py", "_covariances"),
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
    args = p.parse_args(argv)
    n_obj, n_views = (int(x) for x in args.size.lower().split("x"))
    scene = make_scene(args.seed, n_objects=n_obj, n_views=n_views, width=640, height=480, noise_px=0.5)
    dets = scene.detections()
    n_det = sum(len(d) for d in dets.values())
    prof = cProfile.Profile()
    t0 = time.perf_counter()
    prof.enable()
    res = localize_detections(scene.cameras, dets)
    prof.disable()
    wall = time.perf_counter() - t0
    times = phase_times(pstats.Stats(prof))
    lines = [f"# Profile of the pipeline, {args.size} ({n_det} detections)", "",
             f"Command: `.venv/bin/python scripts/profile_localize.py --size {args.size}`", "",
             f"Profiled pipeline wall time {wall:.1f} s (cProfile on; found {len(res.objects)} / {n_obj}).", "",
             "| phase | seconds (profiled) | share | calls |", "|---|---|---|---|"]
    for phase, (sec, calls) in times.items():
        lines.append(f"| {phase} | {sec:.2f} | {100 * sec / wall:.0f} % | {calls} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        atomic_write_text(Path(args.out), text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
