"""The 3D report: estimated ellipsoids scored against ground truth (the paper's Table 3D errors).

Matching: estimates and ground-truth objects are paired by a Hungarian
assignment (``scipy.optimize.linear_sum_assignment``) on centre distance, a
pair being admissible only when the distance is below ``GATE_FACTOR`` (2) times
the ground-truth object's mean radius (a centre further than about one object
diameter away is another object). Unpaired ground truth counts as *misses*,
unpaired estimates as *false objects*.

Errors per matched pair (:func:`quadric_slam.errors3d.ellipsoid_errors`): position
in cm, size in %, rotation in degrees; also the *long-axis error* (degrees, the
angle between the longest axes modulo sign, only where the GT's longest radius
is over 5 % above the others; it leaves out the spin about the long axis, which
the paper's rotation error includes). Spheres (all three GT radii within 5 %)
have no defined rotation: they are left out of the rotation mean and counted.
When ``gt.json`` names a ``kind`` per object, the means are also broken down by
kind; a kind is called *elongated* when the median ratio of its middle to its
largest GT radius is below ``ELONGATED_RATIO`` (0.85) -- only for those is the
orientation observable from the images (for near-round kinds the axis gaps are
sub-pixel, so their rotation error mostly measures noise).
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment

from quadric_slam.ellipsoid import Ellipsoid
from quadric_slam.errors3d import ellipsoid_errors

GATE_FACTOR = 2.0
ELONGATED_RATIO = 0.85


def match_to_ground_truth(estimates: Sequence[Ellipsoid], ground_truth: Sequence[Ellipsoid],
                          gate_factor: float = GATE_FACTOR) -> list[tuple[int, int]]:
    """``(estimate index, gt index)`` pairs: Hungarian on centre distance, gated at ``gate_factor`` x GT mean radius."""
    if not estimates or not ground_truth:
        return []
    e = np.stack([x.center for x in estimates])
    g = np.stack([x.center for x in ground_truth])
    gate = gate_factor * np.array([x.radii.mean() for x in ground_truth])
    d = np.linalg.norm(e[:, None, :] - g[None, :, :], axis=-1)
    ok = d < gate[None, :]
    big = 1e6 + d.max()
    rows, cols = linear_sum_assignment(np.where(ok, d, big))
    return [(int(r), int(c)) for r, c in zip(rows, cols) if ok[r, c]]


def long_axis_error(est: Ellipsoid, gt: Ellipsoid, gap: float = 0.05) -> float | None:
    """Angle (radians, modulo sign) between the longest axes; None unless the GT's longest radius is distinct."""
    rg = np.sort(gt.radii)[::-1]
    if (rg[0] - rg[1]) / rg[0] <= gap:
        return None
    a = gt.rotation[:, int(np.argmax(gt.radii))]
    b = est.rotation[:, int(np.argmax(est.radii))]
    return float(np.arccos(np.clip(abs(float(a @ b)), 0.0, 1.0)))


def _means(rows: list[dict]) -> dict:
    rot = [r["rotation_error_deg"] for r in rows if r["rotation_error_deg"] is not None]
    axis = [r["long_axis_error_deg"] for r in rows if r.get("long_axis_error_deg") is not None]
    return {
        "n": len(rows),
        "position_error_cm": float(np.mean([r["position_error_cm"] for r in rows])) if rows else None,
        "size_error_percent": float(np.mean([r["size_error_percent"] for r in rows])) if rows else None,
        "rotation_error_deg": float(np.mean(rot)) if rot else None,
        "rotation_excluded_spheres": len(rows) - len(rot),
        "long_axis_error_deg": float(np.mean(axis)) if axis else None,
    }


def build_report(estimates: Sequence[Ellipsoid], estimate_ids: Sequence[int], ground_truth: Sequence[Ellipsoid],
                 ground_truth_ids: Sequence[int], kinds: Sequence[str | None] | None = None) -> dict:
    """The report as a JSON-ready dict (see the module docstring)."""
    pairs = match_to_ground_truth(estimates, ground_truth)
    kinds = list(kinds) if kinds is not None else [None] * len(ground_truth)
    rows = []
    for ei, gi in pairs:
        err = ellipsoid_errors(estimates[ei], ground_truth[gi])
        ax = long_axis_error(estimates[ei], ground_truth[gi])
        rows.append({
            "id": int(estimate_ids[ei]), "gt_id": int(ground_truth_ids[gi]), "kind": kinds[gi],
            "shape_kind": err["shape_kind"],
            "position_error_cm": 100.0 * err["position_m"],
            "size_error_percent": 100.0 * err["size_frac"],
            "rotation_error_deg": None if err["rotation_rad"] is None else float(np.degrees(err["rotation_rad"])),
            "long_axis_error_deg": None if ax is None else float(np.degrees(ax)),
        })
    rows.sort(key=lambda r: r["gt_id"])
    matched_e = {ei for ei, _ in pairs}
    matched_g = {gi for _, gi in pairs}
    report = {
        "matching": {"method": "Hungarian assignment on centre distance",
                     "gate": f"{GATE_FACTOR:g} x the ground-truth object's mean radius"},
        "n_ground_truth": len(ground_truth), "n_estimated": len(estimates), "n_matched": len(pairs),
        "misses": [int(ground_truth_ids[g]) for g in range(len(ground_truth)) if g not in matched_g],
        "false_objects": [int(estimate_ids[e]) for e in range(len(estimates)) if e not in matched_e],
        "mean": _means(rows),
        "objects": rows,
    }
    if any(k is not None for k in kinds):
        by_kind = {}
        for kind in sorted({k for k in kinds if k is not None}):
            gts = [g for g, k in zip(ground_truth, kinds) if k == kind]
            ratio = float(np.median([np.sort(g.radii)[1] / np.sort(g.radii)[2] for g in gts]))
            entry = _means([r for r in rows if r["kind"] == kind])
            entry["n_ground_truth"] = len(gts)
            entry["elongated"] = ratio < ELONGATED_RATIO
            entry["orientation_observable"] = entry["elongated"]
            by_kind[kind] = entry
        report["by_kind"] = by_kind
        report["by_kind_note"] = ("orientation is only observable for elongated kinds (median middle/largest radius "
                                  f"< {ELONGATED_RATIO:g}); for near-round kinds the rotation error mostly reflects "
                                  "noise")
    return report


def _fmt(x, spec: str) -> str:
    return "n/a" if x is None else format(x, spec)


def report_markdown(report: dict, title: str = "3D localization report") -> str:
    """A Markdown rendering of :func:`build_report`'s dict."""
    m = report["mean"]
    lines = [f"# {title}", "",
             f"Matched {report['n_matched']} of {report['n_ground_truth']} ground-truth objects "
             f"({report['n_estimated']} estimated; {len(report['misses'])} missed, "
             f"{len(report['false_objects'])} false). "
             f"Matching: {report['matching']['method']}, gated at {report['matching']['gate']}.", "",
             "| | position error (cm) | size error (%) | rotation error (deg) | long-axis error (deg) |",
             "|---|---|---|---|---|",
             f"| mean | {_fmt(m['position_error_cm'], '.3f')} | {_fmt(m['size_error_percent'], '.3f')} | "
             f"{_fmt(m['rotation_error_deg'], '.3f')} | {_fmt(m['long_axis_error_deg'], '.3f')} |", ""]
    if m["rotation_excluded_spheres"]:
        lines += [f"{m['rotation_excluded_spheres']} sphere(s) left out of the rotation mean (rotation undefined).", ""]
    if "by_kind" in report:
        lines += ["## By kind", "",
                  "| kind | n (matched / GT) | position (cm) | size (%) | rotation (deg) | long axis (deg) "
                  "| orientation observable |",
                  "|---|---|---|---|---|---|---|"]
        for kind, k in report["by_kind"].items():
            lines.append(f"| {kind} | {k['n']} / {k['n_ground_truth']} | {_fmt(k['position_error_cm'], '.3f')} | "
                         f"{_fmt(k['size_error_percent'], '.3f')} | {_fmt(k['rotation_error_deg'], '.3f')} | "
                         f"{_fmt(k['long_axis_error_deg'], '.3f')} | "
                         f"{'yes' if k['orientation_observable'] else 'no (near-round)'} |")
        lines += ["", report["by_kind_note"] + ".", ""]
    lines += ["## Per object", "",
              "| id | GT id | kind | shape | position (cm) | size (%) | rotation (deg) | long axis (deg) |",
              "|---|---|---|---|---|---|---|---|"]
    for r in report["objects"]:
        lines.append(f"| {r['id']} | {r['gt_id']} | {r['kind'] or ''} | {r['shape_kind']} | "
                     f"{r['position_error_cm']:.3f} | {r['size_error_percent']:.3f} | "
                     f"{_fmt(r['rotation_error_deg'], '.3f')} | {_fmt(r['long_axis_error_deg'], '.3f')} |")
    if report["misses"]:
        lines += ["", f"Missed ground-truth ids: {', '.join(map(str, report['misses']))}"]
    if report["false_objects"]:
        lines += ["", f"False objects (estimate ids): {', '.join(map(str, report['false_objects']))}"]
    return "\n".join(lines) + "\n"
