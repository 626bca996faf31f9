"""The paper's 3D table (Table 3D, "tab:3D") on the fruit scenes: detector -> multi-view fusion -> errors.

Usage::

    .venv/bin/python scripts/eval_3d.py --weights W.safetensors \
        --scenes data/fruit/scenes3d_3view --scenes10 data/fruit/scenes3d_10view \
        [--baseline-weights MASKRCNN.safetensors] --out results/fusion_3d

Writes ``OUT.json`` (per row: the pooled means, per kind, and every setting's
report) and ``OUT.md`` (the table beside the paper's).

Rows (each over every ``setting_XX`` folder of the scene set):

* ``Ellipse R-CNN, 3 views, equal weighting``: ``localize --no-sigma`` (1 px
  for every ellipse parameter);
* ``Ellipse R-CNN, 3 views, sigma-weighted``: ``localize`` (the detector's sigma);
* ``Ellipse R-CNN, 10 views, sigma-weighted`` (with ``--scenes10``);
* ``exact GT ellipses, 3 views``: the floor, no detector: in each view the exact
  projections ``C* = P Q* P^T`` (poses.json, gt.json) of the GT objects the scene
  set's ``annotations.json`` lists in that view (visible fraction >= 0.3 and
  >= 10 visible pixels, the renderer's rule), in gt.json order, no ``object_id``;
* ``Mask R-CNN+, 3 views`` (with ``--baseline-weights``; no sigma).

Each image is run through the detector once per weights file (one image per
``predict`` call, as ``localize`` does; both ways round, the horizontal-flip
test-time augmentation that ``localize`` runs by default, unless
``--no-flip-tta``); the detections are cached as
``detections.json`` files (a temporary folder, or ``--cache-dir`` to keep and
reuse them), so the two 3-view rows share them. Per setting the code is the one
``localize --views S --poses S/poses.json --gt S/gt.json [--weights W] [--no-sigma]``
runs: :func:`fusion.localize.read_images`, :func:`fusion.pipeline.localize_detections`
(``min_views`` 2, fixed poses), :func:`fusion.report.build_report` (Hungarian on
centre distance, gated at 2 x the GT mean radius); the per-setting ``report``
in OUT.json is the dict localize writes to report.json.

Aggregation: errors are pooled over the matched objects of all settings
(rotation: spheres left out and counted; long-axis error: objects whose GT
longest radius is distinct). Per kind as :mod:`fusion.report` (a kind is
elongated when the median middle/largest GT radius over all its objects is
below 0.85). **Recall** = matched GT objects among those listed in >= 2 views of
the setting's annotations.json / the number of such objects (the objects a
2-view fusion can localize); objects matched although seen in fewer views are
counted apart. **False objects** = estimates with no GT match, summed over settings.
"""
from __future__ import annotations

import argparse
import hashlib
import shutil
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

from detector.coco_format import read_ellipse_coco_set
from detector.flip_tta import CLI_HELP as FLIP_TTA_HELP
from detector.weights_io import config_path_for
from eval.association_metrics import association_precision_recall, label_detections, object_track_labels
from eval.detector_eval import command_line, sha256_prefix
from fusion.association import AssociationConfig
from fusion.localize import DEFAULT_FLIP_TTA, DEFAULT_SCORE_THRESH, detect_images, read_images, score_fraction
from fusion.pipeline import localize_detections
from fusion.report import ELONGATED_RATIO, _means, build_report
from quadric_slam.ellipsoid import project_ellipsoids
from quadric_slam.errors import InputError, positive_float
from quadric_slam.json_fields import integer as json_integer
from quadric_slam.scene_io import (
    Detection, atomic_write_json, atomic_write_text, load_detections, load_ellipsoids, load_poses, save_detections)

#: Table 3D ("tab:3D") of the paper: rotation (deg), position (cm), relative size (%).
PAPER_3D = {"Mask R-CNN+": (37.2, 3.3, 28.5), "Ellipse R-CNN": (12.6, 1.6, 10.3)}


def list_settings(root: Path, max_settings: int | None = None) -> list[Path]:
    settings = sorted(p for p in root.glob("setting_*") if (p / "poses.json").is_file())
    if not settings:
        raise InputError(str(root), None, None, "no setting_XX folders with poses.json")
    return settings[:max_settings] if max_settings else settings


def seen_in_views(root: Path) -> dict[str, dict[int, set[str]]]:
    """``setting name -> gt id -> image names`` where annotations.json lists the object (empty when absent)."""
    path = root / "annotations.json"
    if not path.is_file():
        return {}
    coco = read_ellipse_coco_set(path, need_images=True)
    names = {im.id: im.file_name for im in coco.images}
    out: dict[str, dict[int, set[str]]] = defaultdict(lambda: defaultdict(set))
    for a in coco.annotations:
        if "object_id" not in a.raw:
            raise InputError(str(path), f"annotations[{a.index}]", "object_id",
                             "missing (needed to tell objects apart)")
        setting, _, image = names[a.image_id].partition("/")
        out[setting][json_integer(a.raw["object_id"], str(path), f"annotations[{a.index}]", "object_id")].add(image)
    return out


class DetectionCache:
    """Detector outputs per (weights, setting) as detections.json files under ``folder`` (every
    detection above the model's own threshold, so one cache serves any ``score_thresh``); ``get``
    returns those scoring at least ``score_thresh``."""

    def __init__(self, folder: Path, score_thresh: float = DEFAULT_SCORE_THRESH, scale: float | None = None,
                 fruit_px: float | None = None, flip: bool = False):
        self.folder = folder
        self.flip = flip
        self.score_thresh = float(score_thresh)
        self.scale = scale
        self.fruit_px = fruit_px
        self._detectors: dict[str, object] = {}
        self._tags: dict[str, str] = {}

    def get(self, weights: str, setting: Path, cameras, images_of) -> dict[str, list[Detection]]:
        # the weights and their config: a calibration (score shift, target size) changes the detections
        config = config_path_for(weights)
        tag = self._tags.setdefault(weights, sha256_prefix(weights) + (
            f"_{sha256_prefix(config, 8)}" if config.is_file() else ""))
        # the scene set's full path, not its folder name: two sets may both be called scenes3d_3view
        set_tag = hashlib.sha256(str(setting.parent.resolve()).encode()).hexdigest()[:12]
        # a fixed working scale or fruit size, or flip TTA, gets its own cache (default: the automatic choice)
        scale_tag = ("" if self.scale is None else f"_scale{self.scale:g}") + (
            "" if self.fruit_px is None else f"_fruitpx{self.fruit_px:g}") + ("_flip" if self.flip else "")
        path = self.folder / f"{tag}{scale_tag}" / f"{setting.parent.name}_{set_tag}" / f"{setting.name}.json"
        if not path.is_file():
            if tag not in self._detectors:
                from detector.inference import EllipseDetector

                self._detectors[tag] = EllipseDetector.load(weights)
            det = self._detectors[tag]
            images = images_of()
            out = detect_images(det, {name: images[name] for name in cameras}, scale=self.scale,
                                fruit_px=self.fruit_px, score_thresh=None, flip=self.flip)
            path.parent.mkdir(parents=True, exist_ok=True)
            save_detections(path, out)
        dets = load_detections(path)
        return {n: [d for d in dets.get(n, []) if d.score is None or d.score >= self.score_thresh] for n in cameras}


def gt_ellipse_detections(cameras, gt_records, seen: dict[int, set[str]]) -> dict[str, list[Detection]]:
    """Exact projections of the GT objects listed in each view (all in front of the camera when no listing)."""
    out = {}
    for name, cam in cameras.items():
        objs = [r for r in gt_records if name in seen.get(r.id, ())] if seen else \
               [r for r in gt_records if r.ellipsoid.min_depth(cam) > 0 and not bool(r.ellipsoid.contains(cam.center))]
        ell = project_ellipsoids([r.ellipsoid for r in objs], cam)
        out[name] = [Detection(ellipse=e, score=1.0) for e in ell]
    return out


def evaluate_setting(setting: Path, source: str, use_sigma: bool, cache: DetectionCache, weights: str | None,
                     seen: dict[int, set[str]], association: AssociationConfig | None = None,
                     transform: Callable[[dict, dict, list], dict] | None = None) -> dict:
    """One setting as ``localize`` would run it; returns its report plus counts.

    ``transform(detections, cameras, gt_records) -> detections`` (a diagnostic hook, e.g.
    ``scripts/diagnose_long_axis.py``) edits the detections before the fusion."""
    poses = setting / "poses.json"
    cameras = load_poses(poses, setting)
    gt_path = setting / "gt.json"
    gt_records = load_ellipsoids(gt_path)
    kinds = [r.kind for r in gt_records]
    if source == "gt":
        dets = gt_ellipse_detections(cameras, gt_records, seen)
    else:
        dets = cache.get(weights, setting, cameras, lambda: read_images(setting, cameras, str(poses)))
    if transform is not None:
        dets = transform(dets, cameras, gt_records)
    t0 = time.perf_counter()
    result = localize_detections(cameras, dets, min_views=2, use_sigma=use_sigma, refine_poses=False,
                                 association=association)
    seconds = time.perf_counter() - t0
    index = {r.id: i for i, r in enumerate(gt_records)}
    listed = ({n: [index[g] for g, views in seen.items() if n in views and g in index] for n in cameras}
              if seen else None)
    truth = label_detections(cameras, {n: np.array([d.ellipse for d in ds]).reshape(-1, 5) for n, ds in dets.items()},
                             [r.ellipsoid for r in gt_records], listed)
    correct, placed, associable = association_precision_recall(result, truth)
    gt_id_of = [r.id for r in gt_records]
    track_gt = [[oid, [gt_id_of[k] if k >= 0 else -1 for k in labels]]
                for oid, labels in object_track_labels(result, truth)]
    report = build_report([o.ellipsoid for o in result.objects], [o.id for o in result.objects],
                          [r.ellipsoid for r in gt_records], [r.id for r in gt_records], kinds)
    localizable = sorted(i for i, views in seen.items() if len(views) >= 2)
    in_all_views = {i for i, views in seen.items() if len(views) == len(cameras)}
    matched = {r["gt_id"] for r in report["objects"]}
    radii = {r.id: np.sort(r.ellipsoid.radii) for r in gt_records}
    return {"setting": setting.name, "n_views": len(cameras), "n_detections": result.n_detections,
            "n_localizable_gt": len(localizable), "n_localizable_matched": len(matched & set(localizable)),
            "n_all_views_gt": len(in_all_views), "n_all_views_matched": len(matched & in_all_views),
            "n_matched_seen_in_fewer": len(matched - set(localizable)) if seen else 0,
            "n_false": len(report["false_objects"]), "pipeline_s": seconds,
            "assoc_correct": correct, "assoc_placed": placed, "assoc_associable": associable,
            "gt_kinds_ratio": [[k, float(radii[r.id][1] / radii[r.id][2])] for r, k in zip(gt_records, kinds) if k],
            "object_detections": [[o.id, len(o.detections)] for o in result.objects],
            "object_track_gt": track_gt,
            "report": report}


#: What a matched object's detections are (:func:`track_kind`), in the order the tables list them.
TRACK_KINDS = ("clean", "foreign", "unmatched")
TRACK_KIND_HELP = {
    "clean": "every detection matches the GT object the estimate is matched to",
    "foreign": "at least one detection is of another GT object (an association error)",
    "unmatched": "no detection of another object, but at least one matches no GT object (a false, or badly "
                 "drawn, detection)"}


def track_kind(gt_id: int, detection_gt_ids: list[int]) -> str:
    """One of :data:`TRACK_KINDS` for an estimate matched to GT object ``gt_id`` whose detections match the GT
    objects ``detection_gt_ids`` (-1: none; ellipse IoU >= 0.5 with the exact projection,
    :func:`eval.association_metrics.label_detections`)."""
    if any(g >= 0 and g != gt_id for g in detection_gt_ids):
        return "foreign"
    return "clean" if all(g == gt_id for g in detection_gt_ids) else "unmatched"


def _by_track_kind(settings: list[dict], elongated_kinds: list[str]) -> dict:
    """The matched objects' pooled errors per :func:`track_kind`, with each kind's share of the summed position
    error and the long-axis error of its objects of ``elongated_kinds``; settings without ``object_track_gt``
    (older files) give an empty dict."""
    kinds: dict[str, list[dict]] = {k: [] for k in TRACK_KINDS}
    for s in settings:
        if "object_track_gt" not in s:
            return {}
        members = {int(i): g for i, g in s["object_track_gt"]}
        for o in s["report"]["objects"]:
            kinds[track_kind(int(o["gt_id"]), members.get(int(o["id"]), []))].append(o)
    total = sum(o["position_error_cm"] for rows in kinds.values() for o in rows)
    return {k: {**_means(rows), "position_error_share": (sum(o["position_error_cm"] for o in rows) / total
                                                         if total > 0 else None),
                "elongated_long_axis_error_deg": _means([o for o in rows if o["kind"] in elongated_kinds])[
                    "long_axis_error_deg"]}
            for k, rows in kinds.items()}


def summarise(settings: list[dict]) -> dict:
    rows = [o for s in settings for o in s["report"]["objects"]]
    n_loc = sum(s["n_localizable_gt"] for s in settings)
    out = {"n_settings": len(settings), "mean": _means(rows),
           "n_ground_truth": sum(s["report"]["n_ground_truth"] for s in settings),
           "n_estimated": sum(s["report"]["n_estimated"] for s in settings),
           "n_matched": sum(s["report"]["n_matched"] for s in settings),
           "n_localizable_gt": n_loc,
           "recall": (sum(s["n_localizable_matched"] for s in settings) / n_loc) if n_loc else None,
           "found_of_seen_in_all_views": (sum(s["n_all_views_matched"] for s in settings)
                                          / max(1, sum(s["n_all_views_gt"] for s in settings))),
           "n_matched_seen_in_fewer_views": sum(s["n_matched_seen_in_fewer"] for s in settings),
           "false_objects": sum(s["n_false"] for s in settings),
           "false_objects_per_setting": float(np.mean([s["n_false"] for s in settings])),
           "pipeline_s": sum(s["pipeline_s"] for s in settings),
           "association_precision": (sum(s["assoc_correct"] for s in settings)
                                     / max(1, sum(s["assoc_placed"] for s in settings))),
           "association_recall": (sum(s["assoc_correct"] for s in settings)
                                  / max(1, sum(s["assoc_associable"] for s in settings)))}
    ratios: dict[str, list[float]] = defaultdict(list)
    for s in settings:
        for kind, r in s["gt_kinds_ratio"]:
            ratios[kind].append(r)
    by_kind = {}
    for kind in sorted(ratios):
        entry = _means([o for o in rows if o["kind"] == kind])
        entry["n_ground_truth"] = len(ratios[kind])
        entry["elongated"] = bool(np.median(ratios[kind]) < ELONGATED_RATIO)
        by_kind[kind] = entry
    out["by_kind"] = by_kind
    elong = [o for o in rows if o["kind"] in by_kind and by_kind[o["kind"]]["elongated"]]
    out["elongated_kinds"] = [k for k, v in by_kind.items() if v["elongated"]]
    out["elongated_mean"] = _means(elong)
    out["by_track_kind"] = _by_track_kind(settings, out["elongated_kinds"])
    return out


def _f(x, spec=".1f") -> str:
    return "–" if x is None else format(x, spec)


def markdown(doc: dict) -> str:
    lines = ["# 3D localization on the fruit scenes (the paper's Table 3D)", "",
             f"Command: `{doc['command']}`", "",
             "Weights: " + ", ".join(f"`{w}` (sha256 {h})" for w, h in doc["weights_sha256"].items())
             + ("; each image detected as it is and mirrored (flip TTA, localize's default)" if doc.get("flip_tta")
                else "; each image detected once (`--no-flip-tta`)"), "",
             "| Method | rotation (deg) | position (cm) | size (%) | long axis, elongated kinds (deg) | recall | "
             "found of those seen in all views | false objects (total / per setting) "
             "| association precision / recall | matched / GT | spheres left out |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in doc["rows"]:
        s = r["summary"]
        m = s["mean"]
        lines.append(f"| {r['label']} | {_f(m['rotation_error_deg'])} | {_f(m['position_error_cm'], '.2f')} | "
                     f"{_f(m['size_error_percent'])} | {_f(s['elongated_mean']['long_axis_error_deg'])} | "
                     f"{_f(None if s['recall'] is None else 100 * s['recall'])} % | "
                     f"{_f(100 * s['found_of_seen_in_all_views'])} % | {s['false_objects']} / "
                     f"{s['false_objects_per_setting']:.2f} | {s['association_precision']:.3f} / "
                     f"{s['association_recall']:.3f} | {s['n_matched']} / {s['n_ground_truth']} | "
                     f"{m['rotation_excluded_spheres']} |")
    for name, (rot, pos, size) in PAPER_3D.items():
        lines.append(f"| *paper: {name}* | {rot:.1f} | {pos:.1f} | {size:.1f} | | | | | | | |")
    lines += ["", f"{doc['n_settings']} settings per row. Errors are pooled over the matched objects of all settings "
              "(Hungarian on centre distance, gated at 2 x the GT mean radius: fusion/report.py, as `localize --gt`). "
              "Rotation: spheres (three GT radii within 5 %) left out. Recall: matched GT objects among those the "
              "scene set's annotations.json lists in >= 2 views (visible fraction >= 0.3, >= 10 visible px); "
              "found of those seen in all views: the same among the objects it lists in every view. "
              "False objects: estimates matched to no GT object.", ""]
    if all(r["summary"].get("by_track_kind") for r in doc["rows"]):
        lines += ["## Where the position error comes from: the matched objects by what their detections are", "",
                  "| Method | " + " | ".join(f"{k}: n / position (cm) / size (%) / long axis, elongated (deg) / "
                                           "share of the position error" for k in TRACK_KINDS) + " |",
                  "|---|" + "---:|" * len(TRACK_KINDS)]
        for r in doc["rows"]:
            cells = []
            for k in TRACK_KINDS:
                t = r["summary"]["by_track_kind"][k]
                share = t["position_error_share"]
                share = None if share is None else 100 * share
                cells.append(f"{t['n']} / {_f(t['position_error_cm'], '.2f')} / {_f(t['size_error_percent'])} / "
                             f"{_f(t['elongated_long_axis_error_deg'])} / {_f(share, '.0f')} %")
            lines.append(f"| {r['label']} | " + " | ".join(cells) + " |")
        lines += ["", "A detection is of a GT object when its ellipse IoU with that object's exact projection is "
                  "at least 0.5 (one-to-one, greedy). " + "; ".join(f"{k}: {TRACK_KIND_HELP[k]}" for k in TRACK_KINDS)
                  + ".", ""]
    for r in doc["rows"]:
        s = r["summary"]
        lines += [f"## {r['label']}: per kind", "",
                  "| kind | n (matched / GT) | position (cm) | size (%) | rotation (deg) | long axis (deg) "
                  "| elongated |",
                  "|---|---|---:|---:|---:|---:|---|"]
        for kind, k in s["by_kind"].items():
            lines.append(f"| {kind} | {k['n']} / {k['n_ground_truth']} | {_f(k['position_error_cm'], '.2f')} | "
                         f"{_f(k['size_error_percent'])} | {_f(k['rotation_error_deg'])} | "
                         f"{_f(k['long_axis_error_deg'])} | "
                         f"{'yes' if k['elongated'] else 'no (orientation mostly noise)'} |")
        lines += ["", f"{s['n_matched_seen_in_fewer_views']} matched object(s) were listed in fewer than 2 views; "
                  f"pipeline time {s['pipeline_s']:.1f} s (detection excluded).", ""]
    return "\n".join(lines) + "\n"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--weights", required=True, help="Ellipse R-CNN weights (.safetensors with its .json)")
    p.add_argument("--scenes", required=True, help="3-view scene set (setting_XX folders, annotations.json)")
    p.add_argument("--scenes10", help="10-view scene set (adds the 10-view row)")
    p.add_argument("--baseline-weights", help="Mask R-CNN+ weights (adds its 3-view row)")
    p.add_argument("--out", required=True, help="output stem: writes OUT.json and OUT.md")
    p.add_argument("--cache-dir", help="keep (and reuse) the detections here (default: a temporary folder)")
    p.add_argument("--max-settings", type=int, help="only the first N settings of each set (smoke tests)")
    p.add_argument("--threads", type=int, help="torch CPU threads (default: torch's)")
    p.add_argument("--score-thresh", type=float, default=DEFAULT_SCORE_THRESH,
                   help=f"fuse detections scoring at least this (default {DEFAULT_SCORE_THRESH}, as localize)")
    p.add_argument("--seed-min-score", type=score_fraction, default=AssociationConfig.seed_min_score,
                   help="detections scoring below this never found an object with another weak one "
                        f"(default {AssociationConfig.seed_min_score}, as localize)")
    size = p.add_mutually_exclusive_group()
    size.add_argument("--scale", type=positive_float,
                      help="fixed working scale of the detector (model px per image px); default automatic")
    size.add_argument("--fruit-px", type=positive_float,
                      help="the fruit's typical diameter in image px (sets the scale)")
    p.add_argument("--flip-tta", action=argparse.BooleanOptionalAction, default=DEFAULT_FLIP_TTA,
                   help=FLIP_TTA_HELP + f" (default {'on' if DEFAULT_FLIP_TTA else 'off'}, as localize)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    rows_spec = [("Ellipse R-CNN, 3 views, equal weighting", "scenes", "ellipse_rcnn", False),
                 ("Ellipse R-CNN, 3 views, sigma-weighted", "scenes", "ellipse_rcnn", True)]
    if args.scenes10:
        rows_spec.append(("Ellipse R-CNN, 10 views, sigma-weighted", "scenes10", "ellipse_rcnn", True))
    rows_spec.append(("exact GT ellipses, 3 views", "scenes", "gt", True))
    if args.baseline_weights:
        rows_spec.append(("Mask R-CNN+, 3 views", "scenes", "baseline", False))
    tmp = None
    cache_dir = Path(args.cache_dir) if args.cache_dir else Path(tmp := tempfile.mkdtemp(prefix="eval3d_dets_"))
    cache = DetectionCache(cache_dir, args.score_thresh, args.scale, args.fruit_px, args.flip_tta)
    association = AssociationConfig(seed_min_score=args.seed_min_score)
    weights_of = {"ellipse_rcnn": args.weights, "baseline": args.baseline_weights, "gt": None}
    try:
        sets = {key: Path(getattr(args, key)) for key in ("scenes", "scenes10") if getattr(args, key)}
        settings = {k: list_settings(p, args.max_settings) for k, p in sets.items()}
        seen = {k: seen_in_views(p) for k, p in sets.items()}
        for w in (args.weights, args.baseline_weights):
            if w and not Path(w).is_file():
                raise InputError(w, None, None, "no such weights file")
        rows = []
        for label, key, source, use_sigma in rows_spec:
            t0 = time.perf_counter()
            per = [evaluate_setting(s, source, use_sigma, cache, weights_of[source], seen[key].get(s.name, {}),
                                    association) for s in settings[key]]
            rows.append({"label": label, "scenes": str(sets[key]), "source": source, "use_sigma": use_sigma,
                         "weights": weights_of[source], "summary": summarise(per), "settings": per,
                         "wall_s": time.perf_counter() - t0})
            m = rows[-1]["summary"]["mean"]
            print(f"{label}: rot {_f(m['rotation_error_deg'])} deg, pos {_f(m['position_error_cm'], '.2f')} cm, "
                  f"size {_f(m['size_error_percent'])} %, recall {_f(rows[-1]['summary']['recall'], '.3f')} "
                  f"({rows[-1]['wall_s']:.1f} s)", file=sys.stderr)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    finally:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)
    doc = {"command": command_line(), "score_thresh": args.score_thresh, "seed_min_score": args.seed_min_score,
           "scale": args.scale,
           "fruit_px": args.fruit_px,
           "flip_tta": args.flip_tta,
           "weights_sha256": {w: sha256_prefix(w) for w in (args.weights, args.baseline_weights) if w},
           "n_settings": len(settings["scenes"]),
           "paper": {k: dict(zip(("rotation_error_deg", "position_error_cm", "size_error_percent"), v))
                     for k, v in PAPER_3D.items()},
           "rows": rows}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out.with_suffix(".json"), doc)
    atomic_write_text(out.with_suffix(".md"), markdown(doc))
    print(f"wrote {out.with_suffix('.json')}, {out.with_suffix('.md')}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
