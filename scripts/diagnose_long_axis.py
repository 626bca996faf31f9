"""What limits the 3D long-axis direction of elongated fruit: the detector's 2D angle, axes or centre?

Usage::

    .venv/bin/python scripts/diagnose_long_axis.py --weights detector/weights/fruit.safetensors \
        --scenes data/val3d_512/scenes3d_3view data/val3d8_512/scenes3d_3view --cache-dir CACHE \
        --out results/val3d/long_axis_decomposition

Runs each 3-view setting as ``scripts/eval_3d.py`` does (the same detections, cache, association and
fusion; sigma-weighted), with one part of every detection replaced by that of the GT object it matches
(:func:`eval.association_metrics.label_detections`: ellipse IoU >= 0.5 with the exact projection
``C* = P Q* P^T``); unmatched detections stay as they are:

* ``detector``: the detections as they are (the Table 3D row);
* ``GT angle``: theta from the matched projection, the detector's centre and axes;
* ``GT axes``: a and b from the matched projection, the detector's centre and angle;
* ``GT centre and axes``: everything but the detector's angle;

and, without the detector, the exact GT ellipses of ``eval_3d``'s floor row with Gaussian noise of
``--theta-noise-deg`` on theta only (fixed seed), and with their axis ratio ``a / b`` raised to each
``--ratio-exponent`` (same area; below 1: rounder, as the detector's ellipses of partly hidden fruit
are). Reports the pooled long-axis error of the elongated kinds (as ``eval_3d``: their median middle /
largest GT radius below 0.85), in degrees: its mean and median, the share above 45 deg, the mean
without those, and the objects estimated from 2 and from 3 detections apart. Also the detector's 2D
angle error on its matched detections of objects whose projection is elongated (``a / b >= 1.15``), and
the same binned by the detection's own axis ratio (with the share above 45 deg and the median 1-sigma
of its angle). ``--detector-only``: the detector's row and its 2D angle error only.
Use validation scenes: this is a diagnosis, not a table of results.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from eval_3d import DetectionCache, evaluate_setting, list_settings, seen_in_views, summarise  # this folder

from eval.association_metrics import label_detections
from eval.detector_eval import command_line
from fusion.localize import DEFAULT_SCORE_THRESH
from quadric_slam.ellipse import abs_angle_difference, normalize_ellipses
from quadric_slam.ellipsoid import project_ellipsoids
from quadric_slam.scene_io import Detection, atomic_write_json, atomic_write_text

# a GT projection with a / b at least this is "elongated" in the image (the 2D angle error's population)
ELONGATED_2D_RATIO = 1.15
# the detector's own axis ratio a / b: bins of the 2D angle error's breakdown
OWN_RATIO_BINS = (1.0, 1.1, 1.2, 1.3, np.inf)
PARTS = {"GT angle": (4,), "GT axes": (2, 3), "GT centre and axes": (0, 1, 2, 3)}


def _edit_ellipses(dets: dict, edit) -> dict:
    """The detections with ``edit(view, e)`` applied to each view's ``(n, 5)`` ellipse array, normalised after
    (scores, sigmas and visible boxes kept)."""
    out = {}
    for n, ds in dets.items():
        e = edit(n, np.array([d.ellipse for d in ds], float).reshape(-1, 5))
        out[n] = [Detection(ellipse=x, score=d.score, sigma=d.sigma, visible_box=d.visible_box)
                  for x, d in zip(normalize_ellipses(e) if len(e) else e, ds)]
    return out


def replace_with_gt(columns: tuple[int, ...]):
    """A transform for :func:`eval_3d.evaluate_setting` putting the matched GT projection's ``columns`` of
    ``(cx, cy, a, b, theta)`` into each detection (both normalised, so theta is the major axis's)."""

    def transform(dets: dict, cameras: dict, gt_records: list) -> dict:
        gt = [r.ellipsoid for r in gt_records]
        truth = label_detections(cameras, {n: np.array([d.ellipse for d in ds], float).reshape(-1, 5)
                                           for n, ds in dets.items()}, gt)

        def edit(n: str, e: np.ndarray) -> np.ndarray:
            hit = truth[n] >= 0
            if hit.any():
                g = normalize_ellipses(project_ellipsoids([gt[i] for i in truth[n][hit]], cameras[n]))
                e[np.ix_(hit, columns)] = g[:, columns]
            return e

        return _edit_ellipses(dets, edit)

    return transform


def theta_noise(sigma_deg: float, rng: np.random.Generator):
    """A transform adding N(0, sigma_deg) to every detection's theta (for the exact GT ellipses)."""

    def edit(n: str, e: np.ndarray) -> np.ndarray:
        e[:, 4] += np.radians(sigma_deg) * rng.normal(size=len(e))
        return e

    return lambda dets, cameras, gt_records: _edit_ellipses(dets, edit)


def axis_ratio_power(exponent: float):
    """A transform raising every detection's axis ratio ``a / b`` to ``exponent``, keeping ``a b``."""

    def edit(n: str, e: np.ndarray) -> np.ndarray:
        g, r = np.sqrt(e[:, 2] * e[:, 3]), (e[:, 2] / e[:, 3]) ** exponent
        e[:, 2], e[:, 3] = g * np.sqrt(r), g / np.sqrt(r)
        return e

    return lambda dets, cameras, gt_records: _edit_ellipses(dets, edit)


def recording_angle_errors(errors: list[tuple[float, float, float]], min_ratio: float = ELONGATED_2D_RATIO):
    """A transform that leaves the detections as they are and appends to ``errors``, for each detection
    matched to a GT object whose exact projection has an axis ratio of at least ``min_ratio`` (rounder
    projections have no angle worth scoring), its 2D angle error (deg, modulo 180), its own axis ratio
    ``a / b`` and its angle's 1-sigma (deg; NaN without the uncertainty head)."""

    def transform(dets: dict, cameras: dict, gt_records: list) -> dict:
        gt = [r.ellipsoid for r in gt_records]
        ells = {n: np.array([d.ellipse for d in ds], float).reshape(-1, 5) for n, ds in dets.items()}
        truth = label_detections(cameras, ells, gt)
        for n, e in ells.items():
            hit = truth[n] >= 0 if len(e) else np.zeros(0, bool)
            if hit.any():
                g = normalize_ellipses(project_ellipsoids([gt[i] for i in truth[n][hit]], cameras[n]))
                own = normalize_ellipses(e[hit])
                d = np.degrees(abs_angle_difference(own[:, 4], g[:, 4]))
                sig = np.array([np.nan if x.sigma is None else np.degrees(x.sigma[4])
                                for x, h in zip(dets[n], hit) if h])
                keep = g[:, 2] >= min_ratio * g[:, 3]
                errors.extend(zip(d[keep].tolist(), (own[keep, 2] / own[keep, 3]).tolist(), sig[keep].tolist()))
        return dets

    return transform


def angle_error_by_own_ratio(errors: list[tuple[float, float, float]]) -> list[dict]:
    """The 2D angle errors of :func:`recording_angle_errors` binned by the detection's own axis ratio
    (:data:`OWN_RATIO_BINS`): how many, their mean, the share above 45 deg and the median angle 1-sigma."""
    e = np.array(errors, float).reshape(-1, 3)
    out = []
    for lo, hi in zip(OWN_RATIO_BINS[:-1], OWN_RATIO_BINS[1:]):
        m = (e[:, 1] >= lo) & (e[:, 1] < hi)
        out.append({"own_ratio": [lo, hi if np.isfinite(hi) else None], "n": int(m.sum()),
                    "mean_deg": float(e[m, 0].mean()) if m.any() else None,
                    "share_above_45": float((e[m, 0] > 45).mean()) if m.any() else None,
                    "median_sigma_deg": float(np.nanmedian(e[m, 2])) if m.any() and np.isfinite(e[m, 2]).any()
                    else None})
    return out


def long_axis_row(label: str, settings: list[dict]) -> dict:
    """The pooled long-axis error of the elongated kinds; also without the errors above 45 deg, and
    split by how many detections (views) each object was estimated from."""
    summary = summarise(settings)
    kinds = set(summary["elongated_kinds"])
    errs, views = [], []
    for s in settings:
        count = {int(i): int(n) for i, n in s.get("object_detections", [])}
        for o in s["report"]["objects"]:
            if o["kind"] in kinds and o.get("long_axis_error_deg") is not None:
                errs.append(o["long_axis_error_deg"])
                views.append(count.get(int(o["id"]), 0))
    errs, views = np.array(errs, float), np.array(views, int)

    def stats(x: np.ndarray) -> dict:
        return {"n": int(len(x)), "mean_deg": float(x.mean()) if len(x) else None,
                "share_above_45": float((x > 45).mean()) if len(x) else None}

    return {"label": label, **stats(errs),
            "median_deg": float(np.median(errs)) if len(errs) else None,
            "mean_deg_at_most_45": float(errs[errs <= 45].mean()) if (errs <= 45).any() else None,
            "by_detections": {str(k): stats(errs[views == k]) for k in sorted(set(views.tolist()))},
            "found_of_seen_in_all_views": summary["found_of_seen_in_all_views"]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--weights", required=True)
    p.add_argument("--scenes", nargs="+", required=True, help="3-view scene sets (validation ones)")
    p.add_argument("--cache-dir", required=True, help="eval_3d's detection cache (filled when empty)")
    p.add_argument("--theta-noise-deg", type=float, nargs="*", default=[5.0, 10.0, 15.0])
    p.add_argument("--ratio-exponent", type=float, nargs="*", default=[0.9, 0.7])
    p.add_argument("--detector-only", action="store_true", help="only the detector's row (and its 2D angle error)")
    p.add_argument("--out", required=True, help="output stem: OUT.json and OUT.md")
    args = p.parse_args(argv)
    cache = DetectionCache(Path(args.cache_dir), DEFAULT_SCORE_THRESH, None, None)
    sets = [(Path(s), seen_in_views(Path(s))) for s in args.scenes]

    def run(source: str, transform=None) -> list[dict]:
        return [evaluate_setting(s, source, True, cache, args.weights, seen.get(s.name, {}), transform=transform)
                for root, seen in sets for s in list_settings(root)]

    errors_2d: list[tuple[float, float, float]] = []
    rows = [long_axis_row("detector", run("ellipse_rcnn", recording_angle_errors(errors_2d)))]
    angle_errors = [x[0] for x in errors_2d]
    angle_2d = {"n": len(angle_errors), "mean_deg": float(np.mean(angle_errors)) if angle_errors else None,
                "median_deg": float(np.median(angle_errors)) if angle_errors else None,
                "min_axis_ratio": ELONGATED_2D_RATIO, "by_own_ratio": angle_error_by_own_ratio(errors_2d)}
    if not args.detector_only:
        rows += [long_axis_row(label, run("ellipse_rcnn", replace_with_gt(cols))) for label, cols in PARTS.items()]
    if not args.detector_only:
        rows.append(long_axis_row("exact GT ellipses", run("gt")))
        rows += [long_axis_row(f"exact GT ellipses, theta noise {sigma:g} deg (1 sigma)",
                               run("gt", theta_noise(sigma, np.random.default_rng(0))))
                 for sigma in args.theta_noise_deg]
        rows += [long_axis_row(f"exact GT ellipses, axis ratio a / b to the power {x:g}",
                               run("gt", axis_ratio_power(x))) for x in args.ratio_exponent]
    for r in rows:
        print(f"{r['label']}: n {r['n']}, long axis mean {r['mean_deg']:.1f}, median {r['median_deg']:.1f} deg, "
              f"{100 * r['share_above_45']:.0f} % above 45", file=sys.stderr)
    out = Path(args.out)
    cmd = command_line(["scripts/diagnose_long_axis.py", *argv] if argv is not None else None)
    print(f"2D angle error of matched detections (projection a / b >= {ELONGATED_2D_RATIO}): n {angle_2d['n']}, "
          f"mean {angle_2d['mean_deg']:.1f}, median {angle_2d['median_deg']:.1f} deg", file=sys.stderr)
    atomic_write_json(out.with_suffix(".json"), {"command": cmd, "scenes": args.scenes, "rows": rows,
                                                 "angle_2d_of_matched_detections": angle_2d})
    lines = ["# Long-axis error of the elongated kinds: which part of the detections limits it", "",
             f"Command: `{cmd}`", "",
             "3 views, sigma-weighted, pooled over " + ", ".join(f"`{s}`" for s in args.scenes) + ".", "",
             "| detections | n | mean (deg) | median (deg) | above 45 deg | mean of those <= 45 (deg) | "
             "from 2 / 3 detections: n, mean (deg), above 45 | found (seen in all views) |",
             "|---|---:|---:|---:|---:|---:|---|---:|"]

    def by_views(r: dict) -> str:
        parts = [r["by_detections"].get(k) for k in ("2", "3")]
        return " / ".join("-" if p is None or not p["n"] else
                          f"{p['n']}, {p['mean_deg']:.1f}, {100 * p['share_above_45']:.0f} %" for p in parts)

    lines += [f"| {r['label']} | {r['n']} | {r['mean_deg']:.1f} | {r['median_deg']:.1f} | "
              f"{100 * r['share_above_45']:.0f} % | {r['mean_deg_at_most_45']:.1f} | {by_views(r)} | "
              f"{100 * r['found_of_seen_in_all_views']:.1f} % |" for r in rows]
    lines += ["", f"The detector's 2D angle error on the detections matched to a GT object (ellipse IoU >= 0.5 with "
              f"its exact projection) whose projection has a / b >= {ELONGATED_2D_RATIO}: mean "
              f"{angle_2d['mean_deg']:.1f} deg, median {angle_2d['median_deg']:.1f} deg, n {angle_2d['n']}.", "",
              "The same by the detection's own axis ratio a / b:", "",
              "| own a / b | n | mean angle error (deg) | above 45 deg | median angle 1-sigma (deg) |",
              "|---|---:|---:|---:|---:|"]
    for b in angle_2d["by_own_ratio"]:
        lo, hi = b["own_ratio"]
        span = f"{lo:g}-{hi:g}" if hi is not None else f">= {lo:g}"
        lines.append(f"| {span} | {b['n']} | " + (" | ".join(["-"] * 3) if not b["n"] else
                     f"{b['mean_deg']:.1f} | {100 * b['share_above_45']:.0f} % | "
                     + ("-" if b["median_sigma_deg"] is None else f"{b['median_sigma_deg']:.1f}")) + " |")
    atomic_write_text(out.with_suffix(".md"), "\n".join(lines) + "\n")
    print(f"wrote {out.with_suffix('.md')} and {out.with_suffix('.json')}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
