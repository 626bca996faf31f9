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
are). Reports the pooled long-axis error of the
elongated kinds (as ``eval_3d``: their median middle / largest GT radius below 0.85), in degrees, and the
detector's 2D angle error on its matched detections of objects whose projection is elongated
(``a / b >= 1.15``). ``--detector-only``: the detector's row and its 2D angle error only.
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


def recording_angle_errors(errors: list[float], min_ratio: float = ELONGATED_2D_RATIO):
    """A transform that leaves the detections as they are and appends to ``errors`` the 2D angle error
    (deg, modulo 180) of each detection matched to a GT object whose exact projection has an axis ratio
    of at least ``min_ratio`` (rounder projections have no angle worth scoring)."""

    def transform(dets: dict, cameras: dict, gt_records: list) -> dict:
        gt = [r.ellipsoid for r in gt_records]
        ells = {n: np.array([d.ellipse for d in ds], float).reshape(-1, 5) for n, ds in dets.items()}
        truth = label_detections(cameras, ells, gt)
        for n, e in ells.items():
            hit = truth[n] >= 0 if len(e) else np.zeros(0, bool)
            if hit.any():
                g = normalize_ellipses(project_ellipsoids([gt[i] for i in truth[n][hit]], cameras[n]))
                d = abs_angle_difference(normalize_ellipses(e[hit])[:, 4], g[:, 4])
                errors.extend(np.degrees(d[g[:, 2] >= min_ratio * g[:, 3]]).tolist())
        return dets

    return transform


def long_axis_row(label: str, settings: list[dict]) -> dict:
    summary = summarise(settings)
    kinds = set(summary["elongated_kinds"])
    errs = np.array([o["long_axis_error_deg"] for s in settings for o in s["report"]["objects"]
                     if o["kind"] in kinds and o.get("long_axis_error_deg") is not None], float)
    return {"label": label, "n": int(len(errs)),
            "mean_deg": float(errs.mean()) if len(errs) else None,
            "median_deg": float(np.median(errs)) if len(errs) else None,
            "share_above_45": float((errs > 45).mean()) if len(errs) else None,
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

    errors_2d: list[float] = []
    rows = [long_axis_row("detector", run("ellipse_rcnn", recording_angle_errors(errors_2d)))]
    angle_2d = {"n": len(errors_2d), "mean_deg": float(np.mean(errors_2d)) if errors_2d else None,
                "median_deg": float(np.median(errors_2d)) if errors_2d else None, "min_axis_ratio": ELONGATED_2D_RATIO}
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
             "| detections | n | mean (deg) | median (deg) | above 45 deg | found (seen in all views) |",
             "|---|---:|---:|---:|---:|---:|"]
    lines += [f"| {r['label']} | {r['n']} | {r['mean_deg']:.1f} | {r['median_deg']:.1f} | "
              f"{100 * r['share_above_45']:.0f} % | {100 * r['found_of_seen_in_all_views']:.1f} % |" for r in rows]
    lines += ["", f"The detector's 2D angle error on the detections matched to a GT object (ellipse IoU >= 0.5 with "
              f"its exact projection) whose projection has a / b >= {ELONGATED_2D_RATIO}: mean "
              f"{angle_2d['mean_deg']:.1f} deg, median {angle_2d['median_deg']:.1f} deg, n {angle_2d['n']}."]
    atomic_write_text(out.with_suffix(".md"), "\n".join(lines) + "\n")
    print(f"wrote {out.with_suffix('.md')} and {out.with_suffix('.json')}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
