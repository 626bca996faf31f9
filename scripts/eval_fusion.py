"""Evaluate the fusion pipeline (association + closed form + GTSAM) on multi-view scenes.

Usage::

    .venv/bin/python scripts/eval_fusion.py [--data data/fruit] [--scenes 10] [--narrow-scenes 12]
        [--shape-prior-mode auto|always|off] [--only PREFIXES] [--seed 0] [--seeds 1] [--out results/fusion_eval]

``--seeds N`` reruns each noisy set with N draws of the simulated detections (seeds ``SEED`` to
``SEED + N - 1``) and sums over them: one draw of 10 scenes has only a handful of false objects, so a
difference of one between two codes is noise. The JSON lists the false objects of each draw.

(a) **Exact ellipses, 3 views**: for each scene of ``DATA/scenes3d_3view/setting_XX``
    (the fruit renderer's poses and ground truth), the detections are the exact
    projections ``C* = P Q* P^T`` of every GT ellipsoid whose ellipse centre lies
    in the image, in random order and without ``object_id``. Checks that every
    object seen in all 3 views is found and reports the mean errors.
(b) **Noisy detections, 10 views** (``scenes3d_10view``): 1 px Gaussian noise on
    ``cx, cy, a, b`` (theta: 1 px / a rad), 10 % of the detections dropped and
    10 % false positives added (random position, a size drawn from the view's
    detections). Reports association precision / recall and the 3D errors.

Without the fruit data (or with ``--synthetic``), and in addition as a dense-cluster
check, the same runs use ``eval/fusion_scenes.py`` scenes (40 touching
objects, 640 x 480). The pipeline runs through its Python API
(:func:`fusion.pipeline.localize_detections`), the same code as ``localize``.

**Narrow baseline** (``(n...)`` sets, ``--narrow-scenes`` scenes each, 12 by default): scenes of
``eval/fusion_scenes.py`` with the views inside a cone of 30-45 degrees (``cone_deg``, drawn
per scene; the first two views at the cone's full angle), as a camera moving along an orchard row
sees a cluster: touching fruit clusters (8-20 fruit of the fruit kinds, 128 x 128) and touching
40-object clusters (640 x 480), each with exact ellipses in 3 views and noisy ones in 10 views.

The 10-view sets also run with ``--min-views 3``: with only two views any two
ellipses that pass the epipolar and size gates fit some ellipsoid, so pairs of
false positives can make false 2-view objects; three views rule them out.

Association precision / recall (detection level): each track is labelled with
the object most of its detections belong to; a detection in a track is correct
when it belongs to that object and the track is the largest one with that
label. Precision = correct / detections placed in tracks; recall = correct /
detections of objects detected in at least two views.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

from eval.association_metrics import association_precision_recall
from fusion.pipeline import localize_detections
from fusion.report import build_report
from quadric_slam.camera import Camera
from quadric_slam.ellipse import normalize_ellipses
from quadric_slam.ellipsoid import Ellipsoid, project_ellipsoids
from quadric_slam.projection import project_dual_quadrics
from quadric_slam.scene_io import Detection, atomic_write_json, atomic_write_text, load_ellipsoids, load_poses
from eval.fusion_scenes import make_scene


def simulate_detections(cameras: dict[str, Camera], gt: list[Ellipsoid], rng: np.random.Generator,
                        noise_px: float = 0.0, miss_rate: float = 0.0,
                        false_rate: float = 0.0) -> tuple[dict[str, list[Detection]], dict[str, np.ndarray]]:
    """Detections (no object_id) and their true object index per view (-1: false positive)."""
    dets, truth = {}, {}
    for name, cam in cameras.items():
        ok = project_dual_quadrics(cam.P, np.stack([g.dual_quadric() for g in gt])).valid if gt else np.zeros(0, bool)
        e = np.zeros((len(gt), 5))
        if ok.any():
            e[ok] = project_ellipsoids([g for g, k in zip(gt, ok) if k], cam)
        inside = ok & (e[:, 0] >= 0) & (e[:, 0] <= cam.width - 1) & (e[:, 1] >= 0) & (e[:, 1] <= cam.height - 1)
        t = np.flatnonzero(inside)
        e = e[inside]
        if miss_rate:
            keep = rng.random(len(e)) >= miss_rate
            e, t = e[keep], t[keep]
        if noise_px:
            e = e.copy()
            e[:, :4] += rng.normal(scale=noise_px, size=(len(e), 4))
            e[:, 2:4] = np.maximum(e[:, 2:4], 0.5)
            e[:, 4] += rng.normal(size=len(e)) * noise_px / e[:, 2]
            e = normalize_ellipses(e)
        n_false = int(rng.binomial(len(e), false_rate)) if false_rate and len(e) else 0
        if n_false:
            s = rng.choice(np.sqrt(e[:, 2] * e[:, 3]), n_false) * rng.uniform(0.8, 1.2, n_false)
            asp = rng.uniform(1.0, 1.4, n_false)
            fake = np.stack([rng.uniform(0, cam.width - 1, n_false), rng.uniform(0, cam.height - 1, n_false),
                             s * np.sqrt(asp), s / np.sqrt(asp), rng.uniform(-np.pi / 2, np.pi / 2, n_false)], axis=1)
            e = np.vstack([e, normalize_ellipses(fake)])
            t = np.concatenate([t, -np.ones(n_false, np.int64)])
        perm = rng.permutation(len(e))
        e, t = e[perm], t[perm]
        dets[name] = [Detection(ellipse=x, score=1.0) for x in e]
        truth[name] = t
    return dets, truth


def seen_in_all(cameras: dict[str, Camera], truth: dict[str, np.ndarray], n_gt: int) -> list[int]:
    return [k for k in range(n_gt) if all((truth[n] == k).any() for n in cameras)]


def seen_in_at_least(truth: dict[str, np.ndarray], n_gt: int, n_views: int) -> list[int]:
    """GT indices detected (true detections) in at least ``n_views`` views."""
    counts = np.zeros(n_gt, np.int64)
    for t in truth.values():
        counts[np.unique(t[t >= 0])] += 1
    return [int(k) for k in np.flatnonzero(counts >= n_views)]


def run_scene(cameras, gt, kinds, gt_ids, rng, min_views: int = 2, prior: dict | None = None, **noise) -> dict:
    dets, truth = simulate_detections(cameras, gt, rng, **noise)
    t0 = time.perf_counter()
    res = localize_detections(cameras, dets, min_views=min_views, **(prior or {}))
    elapsed = time.perf_counter() - t0
    rep = build_report([o.ellipsoid for o in res.objects], [o.id for o in res.objects], gt, gt_ids, kinds)
    matched_gt = {r["gt_id"] for r in rep["objects"]}
    all_views = seen_in_all(cameras, truth, len(gt))
    three = seen_in_at_least(truth, len(gt), 3)
    c, p, a = association_precision_recall(res, truth)
    return {"report": rep, "seen_in_all_views": len(all_views),
            "found_of_seen_in_all": sum(1 for k in all_views if gt_ids[k] in matched_gt),
            "seen_in_3": len(three), "found_of_seen_in_3": sum(1 for k in three if gt_ids[k] in matched_gt),
            "implausible": sum(len(u.detections) > 0 for u in res.unlocalized if u.reason.startswith("implausible")),
            "correct": c, "placed": p, "associable": a, "seconds": elapsed,
            "n_detections": sum(len(d) for d in dets.values())}


def fruit_scenes(root: Path, n: int):
    settings = sorted(p for p in root.glob("setting_*") if (p / "poses.json").is_file())[:n]
    for s in settings:
        cams = load_poses(s / "poses.json", s)
        recs = load_ellipsoids(s / "gt.json")
        yield s.name, cams, [r.ellipsoid for r in recs], [r.kind for r in recs], [r.id for r in recs]


def factory_scenes(n: int, n_views: int, n_objects: int = 40):
    for seed in range(n):
        sc = make_scene(1000 + seed, n_objects=n_objects, n_views=n_views, width=640, height=480)
        yield f"factory_{seed:02d}", sc.cameras, sc.ellipsoids, None, list(range(len(sc.ellipsoids)))


def narrow_scenes(n: int, n_views: int, fruit: bool, seed0: int = 5000):
    """Narrow-baseline scenes (views in a 30-45 deg cone): fruit clusters at 128 px, or 40 touching objects at
    640 x 480.

    The cone angle and, for fruit, the cluster size (8-20) are drawn per scene from ``seed0 + index``;
    the 3- and 10-view sets of one index share the cluster.
    """
    for i in range(n):
        rng = np.random.default_rng(seed0 + i)
        cone = float(rng.uniform(30.0, 45.0))
        if fruit:
            sc = make_scene(seed0 + i, n_objects=int(rng.integers(8, 21)), n_views=n_views, width=128, height=128,
                            cone_deg=cone, fruit=True)
            kinds = sc.kinds
        else:
            sc = make_scene(seed0 + 100 + i, n_objects=40, n_views=n_views, width=640, height=480, cone_deg=cone)
            kinds = None
        yield f"narrow_{i:02d}", sc.cameras, sc.ellipsoids, kinds, list(range(len(sc.ellipsoids)))


def summarise(name: str, runs: list[dict]) -> dict:
    rows = [r for run in runs for r in run["report"]["objects"]]
    rot = [r["rotation_error_deg"] for r in rows if r["rotation_error_deg"] is not None]
    out = {
        "set": name, "scenes": len(runs),
        "objects_gt": sum(r["report"]["n_ground_truth"] for r in runs),
        "seen_in_all_views": sum(r["seen_in_all_views"] for r in runs),
        "found_of_seen_in_all": sum(r["found_of_seen_in_all"] for r in runs),
        "seen_in_3": sum(r["seen_in_3"] for r in runs),
        "found_of_seen_in_3": sum(r["found_of_seen_in_3"] for r in runs),
        "dropped_implausible": sum(r["implausible"] for r in runs),
        "matched": sum(r["report"]["n_matched"] for r in runs),
        "false_objects": sum(len(r["report"]["false_objects"]) for r in runs),
        "mean_position_error_mm": 10.0 * float(np.mean([r["position_error_cm"] for r in rows])) if rows else None,
        "mean_size_error_percent": float(np.mean([r["size_error_percent"] for r in rows])) if rows else None,
        "mean_rotation_error_deg": float(np.mean(rot)) if rot else None,
        "rotation_excluded_spheres": len(rows) - len(rot),
        "association_precision": sum(r["correct"] for r in runs) / max(sum(r["placed"] for r in runs), 1),
        "association_recall": sum(r["correct"] for r in runs) / max(sum(r["associable"] for r in runs), 1),
        "seconds_per_scene": float(np.mean([r["seconds"] for r in runs])),
        "detections_per_scene": float(np.mean([r["n_detections"] for r in runs])),
    }
    kinds = sorted({r["kind"] for r in rows if r.get("kind")})
    if kinds:
        by = {}
        for k in kinds:
            kr = [r for r in rows if r["kind"] == k]
            krot = [r["rotation_error_deg"] for r in kr if r["rotation_error_deg"] is not None]
            elongated = any(run["report"].get("by_kind", {}).get(k, {}).get("elongated") for run in runs)
            kax = [r["long_axis_error_deg"] for r in kr if r.get("long_axis_error_deg") is not None]
            by[k] = {"n": len(kr), "elongated": bool(elongated),
                     "mean_long_axis_error_deg": float(np.mean(kax)) if kax else None,
                     "mean_position_error_mm": 10.0 * float(np.mean([r["position_error_cm"] for r in kr])),
                     "mean_size_error_percent": float(np.mean([r["size_error_percent"] for r in kr])),
                     "mean_rotation_error_deg": float(np.mean(krot)) if krot else None}
        out["by_kind"] = by
    return out


def _f(x, spec):
    return "n/a" if x is None else format(x, spec)


def markdown(summaries: list[dict], sources: dict, command: str) -> str:
    lines = ["# Multi-view fusion: association and 3D accuracy", "",
             f"Command: `{command}`", "",
             "Pipeline: geometric cross-view association (no object_id, no appearance) -> closed-form dual-quadric "
             "initialisation -> joint GTSAM refinement (Huber, sigma 1 px), via "
             "`fusion.pipeline.localize_detections`.", "",
             "Data: " + "; ".join(f"{k}: {v}" for k, v in sources.items()) + ".", "",
             "| set | scenes | det./scene | found (seen in all views) | found (seen in >= 3 views) "
             "| dropped as implausible | matched / GT | false objects | assoc. precision | assoc. recall "
             "| position (mm) | size (%) | rotation (deg) | s / scene |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in summaries:
        lines.append(f"| {s['set']} | {s['scenes']} | {s['detections_per_scene']:.0f} | "
                     f"{s['found_of_seen_in_all']} / {s['seen_in_all_views']} | "
                     f"{s['found_of_seen_in_3']} / {s['seen_in_3']} | {s['dropped_implausible']} | "
                     f"{s['matched']} / {s['objects_gt']} | {s['false_objects']} | {s['association_precision']:.4f} | "
                     f"{s['association_recall']:.4f} | {_f(s['mean_position_error_mm'], '.4f')} | "
                     f"{_f(s['mean_size_error_percent'], '.4f')} | "
                     f"{_f(s['mean_rotation_error_deg'], '.4f')} | {s['seconds_per_scene']:.2f} |")
    multi = [s for s in summaries if len(s.get("seeds", [])) > 1]
    if multi:
        lines += ["", "Scenes count every draw: " + "; ".join(
            f"{s['set']}: seeds {s['seeds'][0]}-{s['seeds'][-1]}, false objects per draw "
            f"{', '.join(map(str, s['false_objects_by_seed']))}" for s in multi) + "."]
    lines += ["", "Rotation: mean over objects whose GT radii are not all within 5 % "
              "(spheres left out; counts in the JSON). "
              "Position/size/rotation errors are means over matched objects "
              "(Hungarian on centre distance, gate 2x GT mean radius).", ""]
    for s in summaries:
        if "by_kind" in s:
            lines += [f"## {s['set']}: by kind", "",
                      "| kind | n | elongated (orientation observable) | position (mm) | size (%) | rotation (deg) "
                      "| long-axis (deg) |",
                      "|---|---|---|---|---|---|---|"]
            for k, v in s["by_kind"].items():
                lines.append(f"| {k} | {v['n']} | {'yes' if v['elongated'] else 'no'} | "
                             f"{v['mean_position_error_mm']:.4f} | {v['mean_size_error_percent']:.4f} | "
                             f"{_f(v['mean_rotation_error_deg'], '.4f')} | "
                             f"{_f(v['mean_long_axis_error_deg'], '.4f')} |")
            lines += ["", "With noisy ellipses the near-round kinds' rotation error mostly measures noise: "
                      "their axis gaps (6-8 %) are below a pixel at this image size, so only the elongated kinds' "
                      "orientation is observable; and the paper's rotation error also counts the spin about the long "
                      "axis, set by the small gap between the two shorter radii, "
                      "so the long-axis error is the observable part for elongated fruit.", ""]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", default=str(ROOT / "data" / "fruit"))
    p.add_argument("--scenes", type=int, default=10)
    p.add_argument("--synthetic", action="store_true", help="use only the scene factory")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--seeds", type=int, default=1,
                   help="run each noisy set with this many draws of the simulated detections (seeds SEED, SEED+1, ...) "
                        "and sum over them; exact sets are drawn once (default 1)")
    p.add_argument("--out", default=str(ROOT / "results" / "fusion_eval"))
    p.add_argument("--narrow-scenes", type=int, default=12, help="scenes per narrow-baseline set (0: none)")
    p.add_argument("--shape-prior-mode", choices=("auto", "always", "off"), default="auto",
                   help="the pipeline's shape prior: 'auto' (default), 'always' (on every object: measures its cost), "
                        "'off'")
    p.add_argument("--only", default=None,
                   help="comma-separated set-name prefixes to run, e.g. '(n' for the narrow sets only (default: all)")
    args = p.parse_args(argv)
    if args.seeds < 1:
        p.error(f"--seeds must be at least 1, got {args.seeds}")
    data = Path(args.data)
    noisy = dict(noise_px=1.0, miss_rate=0.1, false_rate=0.1)
    plans = []
    sources = {}
    have_fruit = not args.synthetic and (data / "scenes3d_3view").is_dir() and (data / "scenes3d_10view").is_dir()
    if have_fruit:
        plans.append(("(a) fruit 3-view, exact", lambda: fruit_scenes(data / "scenes3d_3view", args.scenes), {}))
        plans.append(("(b) fruit 10-view, 1 px + 10 % miss + 10 % FP",
                      lambda: fruit_scenes(data / "scenes3d_10view", args.scenes), noisy))
        sources["fruit"] = (f"{data}/scenes3d_3view and scenes3d_10view (eval/fruit_scenes.py; 128x128, 8-20 fruit), "
                            f"first {args.scenes} settings")
        plans.append(("(b) same, --min-views 3", lambda: fruit_scenes(data / "scenes3d_10view", args.scenes),
                      {**noisy, "min_views": 3}))
    plans.append(("(a') factory 3-view, exact", lambda: factory_scenes(args.scenes, 3), {}))
    plans.append(("(b') factory 10-view, 1 px + 10 % miss + 10 % FP", lambda: factory_scenes(args.scenes, 10), noisy))
    plans.append(("(b') same, --min-views 3", lambda: factory_scenes(args.scenes, 10), {**noisy, "min_views": 3}))
    sources["factory"] = f"eval/fusion_scenes.py, {args.scenes} scenes of 40 touching objects, 640x480"
    nn = args.narrow_scenes
    if nn > 0:
        plans.append(("(n1) narrow fruit 3-view, exact", lambda: narrow_scenes(nn, 3, True), {}))
        plans.append(("(n2) narrow fruit 10-view, 1 px + 10 % miss + 10 % FP", lambda: narrow_scenes(nn, 10, True),
                      noisy))
        plans.append(("(n3) narrow touching 3-view, exact", lambda: narrow_scenes(nn, 3, False), {}))
        plans.append(("(n4) narrow touching 10-view, 1 px + 10 % miss + 10 % FP",
                      lambda: narrow_scenes(nn, 10, False), noisy))
        sources["narrow"] = (f"eval/fusion_scenes.py cone_cameras (30-45 deg cone), {nn} scenes per set: "
                             "touching fruit clusters (8-20, fruit kinds, 128x128) and 40 touching objects (640x480)")
    if args.only:
        prefixes = [x.strip() for x in args.only.split(",") if x.strip()]
        plans = [pl for pl in plans if any(pl[0].startswith(x) for x in prefixes)]
    summaries = []
    prior = {"shape_prior": None} if args.shape_prior_mode == "off" else {"shape_prior_mode": args.shape_prior_mode}
    for name, scenes, noise in plans:
        seeds = range(args.seed, args.seed + (args.seeds if noise else 1))
        runs, false_by_seed = [], []
        for seed in seeds:
            rng = np.random.default_rng(seed)  # the same simulated detections for a set and its "same, ..." variant
            part = [run_scene(c, g, k, ids, rng, prior=prior, **noise) for _, c, g, k, ids in scenes()]
            false_by_seed.append(sum(len(r["report"]["false_objects"]) for r in part))
            runs += part
        s = summarise(name, runs)
        s["seeds"] = list(seeds)
        s["false_objects_by_seed"] = false_by_seed
        summaries.append(s)
        print(f"{name}: found {s['found_of_seen_in_all']}/{s['seen_in_all_views']} "
              f"(>=3 views {s['found_of_seen_in_3']}/{s['seen_in_3']}), "
              f"false {s['false_objects']}, implausible {s['dropped_implausible']}, "
              f"precision {s['association_precision']:.4f}, "
              f"recall {s['association_recall']:.4f}, position {_f(s['mean_position_error_mm'], '.4f')} mm, "
              f"size {_f(s['mean_size_error_percent'], '.4f')} %, "
              f"rotation {_f(s['mean_rotation_error_deg'], '.4f')} deg", flush=True)
    command = ".venv/bin/python scripts/eval_fusion.py" + (" " + " ".join(argv) if argv
                                                           else " " + " ".join(sys.argv[1:])).rstrip()
    out = Path(args.out)
    atomic_write_json(out.with_suffix(".json"), {"sources": sources, "summaries": summaries})
    atomic_write_text(out.with_suffix(".md"), markdown(summaries, sources, command.strip()))
    print(f"wrote {out.with_suffix('.md')} and {out.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
