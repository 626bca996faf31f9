"""Compare two ``scripts/eval_3d.py`` results object by object: on the GT objects both runs matched.

    .venv/bin/python scripts/compare_3d_objects.py BEFORE.json AFTER.json [--row 1]

The pooled means of ``eval_3d`` (``fusion/report.py``) average over each run's own matched objects, so a
run that matches a few more hard objects (or different ones) can look worse on every error while it is
better on each object it shares with the other. This prints, for the objects both runs matched (same
setting, same GT id), the mean and median position error (cm), size error (%) and long-axis error of
the elongated kinds (deg) of each run, the share of objects on which AFTER is better, and the mean
position error of the objects only one run matched. ``--row``: which row of the tables (default 1,
sigma-weighted).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from quadric_slam.errors import InputError, run_command  # noqa: E402

METRICS = ("position_error_cm", "size_error_percent", "long_axis_error_deg")


def matched_objects(path: str, row: int) -> dict[tuple[str, int], dict]:
    """``{(setting, gt_id): object record}`` of one row of an ``eval_3d`` results file, each record with
    ``elongated``: whether the report calls its kind elongated (``fusion.report``; only those have a
    long axis to score)."""
    try:
        rows = json.loads(Path(path).read_text())["rows"]
        settings = rows[row]["settings"]
        return {(s["setting"], o["gt_id"]): {**o, "elongated": bool(
                    s["report"].get("by_kind", {}).get(o.get("kind"), {}).get("elongated", False))}
                for s in settings for o in s["report"]["objects"]}
    except (OSError, ValueError, KeyError, IndexError, TypeError, AttributeError) as exc:
        raise InputError(path, f"rows[{row}]", "settings", f"not an eval_3d results file ({exc})") from None


def run(args: argparse.Namespace) -> int:
    before, after = matched_objects(args.before, args.row), matched_objects(args.after, args.row)
    common = sorted(set(before) & set(after))
    print(f"matched: {len(before)} before, {len(after)} after, {len(common)} by both")
    for metric in METRICS:
        keys = [k for k in common if metric != "long_axis_error_deg" or before[k]["elongated"]]
        if not keys:
            continue
        x = np.array([before[k][metric] for k in keys], float)
        y = np.array([after[k][metric] for k in keys], float)
        print(f"{metric} ({len(keys)} objects): mean {x.mean():.3f} -> {y.mean():.3f}, median {np.median(x):.3f} -> "
              f"{np.median(y):.3f}, after better on {100 * np.mean(y < x):.0f} %")
    for name, own, other in (("before only", before, after), ("after only", after, before)):
        keys = [k for k in own if k not in other]
        pos = np.mean([own[k]["position_error_cm"] for k in keys]) if keys else float("nan")
        print(f"{name}: {len(keys)} objects, mean position error {pos:.2f} cm")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("before", help="eval_3d results .json")
    p.add_argument("after", help="eval_3d results .json")
    p.add_argument("--row", type=int, default=1, help="table row (default 1: sigma-weighted)")
    args = p.parse_args(argv)
    return run_command("compare_3d_objects", lambda: run(args), error_prefix="compare_3d_objects: error: ")


if __name__ == "__main__":
    raise SystemExit(main())
