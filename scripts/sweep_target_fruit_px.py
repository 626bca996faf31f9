"""Choose a native-scale model's ``target_fruit_px`` on validation images: the object diameter (px,
at the model input) that the automatic scale choice and ``--fruit-px`` bring objects to.

The model is trained on crops whose objects are about ``fruit_px`` across, with a scale jitter;
the size at which it detects best need not be that centre. For each candidate target this script
writes a copy of the weights' JSON with ``model.target_fruit_px`` set (the tensors are linked, not
copied), runs ``scripts/eval_3d.py`` on each 3-view scene set and ``python -m eval real-photos`` on
each real split, and tabulates what the 3D table and the photos give::

    python scripts/sweep_target_fruit_px.py --weights detector/weights/fruit.safetensors \\
        --targets 32 40 48 56 --scenes data/val3d_512/scenes3d_3view data/val3d_128/scenes3d_3view \\
        --real-set ../shared/data/real/acfr_apples/val/annotations.json --out results/scale_target/sweep

``--write T`` then stores ``target_fruit_px = T`` in the weights' own JSON, with the command and the
sweep's table under ``metadata.target_fruit_px_calibration``.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from detector.weights_io import config_path_for
from eval.detector_eval import command_line
from quadric_slam.errors import InputError, positive_float, run_command
from quadric_slam.scene_io import atomic_write_json, atomic_write_text

EVAL_3D = Path(__file__).resolve().with_name("eval_3d.py")


def weights_with_target(weights: Path, target: float, folder: Path) -> Path:
    """A weights file in ``folder`` whose config has ``model.target_fruit_px = target`` (the
    tensors hard-linked where possible, else copied)."""
    folder.mkdir(parents=True, exist_ok=True)
    out = folder / weights.name
    try:
        os.link(weights, out)
    except OSError:
        shutil.copyfile(weights, out)
    doc = json.loads(config_path_for(weights).read_text())
    doc["model"]["target_fruit_px"] = float(target)
    atomic_write_json(config_path_for(out), doc)
    return out


def _run(cmd: list[str]) -> None:
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-2000:]}")


def scene_row(weights: Path, scenes: Path, work: Path, threads: int | None) -> dict:
    """The sigma-weighted detector row of scripts/eval_3d.py on one 3-view scene set."""
    out = work / "eval3d"
    cmd = [sys.executable, str(EVAL_3D), "--weights", str(weights), "--scenes", str(scenes), "--out", str(out)]
    if threads:
        cmd += ["--threads", str(threads)]
    _run(cmd)
    doc = json.loads(out.with_suffix(".json").read_text())
    row = next(r for r in doc["rows"] if r["source"] == "ellipse_rcnn" and r["use_sigma"])
    s = row["summary"]
    return {"found_all_views": s["found_of_seen_in_all_views"], "recall": s["recall"],
            "false_objects": s["false_objects"], "association_precision": s["association_precision"],
            "position_cm": s["mean"]["position_error_cm"], "size_percent": s["mean"]["size_error_percent"],
            "long_axis_deg": s["elongated_mean"]["long_axis_error_deg"]}


def real_row(weights: Path, split: Path, work: Path) -> dict:
    """F1 / precision / recall at score 0.5, box AP50 and the time per image of ``eval real-photos``."""
    out = work / "real"
    _run([sys.executable, "-m", "eval", "real-photos", "--weights", str(weights), "--set", str(split),
          "--out", str(out)])
    m = json.loads((out / "metrics.json").read_text())
    t = m["at_threshold"]
    return {"f1": t["f1"], "precision": t["precision"], "recall": t["recall"],
            "ap50": m["box_ap"].get("AP50"), "seconds_per_image": m["timing"]["seconds_per_image"],
            "mean_scale": m["timing"]["mean_scale"]}


def _set_name(path: Path) -> str:
    parts = path.resolve().parts
    return "/".join(parts[-3:-1]) if path.name == "annotations.json" else "/".join(parts[-2:])


def markdown(doc: dict) -> str:
    lines = ["# The target object size of the automatic scale choice (`target_fruit_px`)", "",
             f"Command: `{doc['command']}`", "",
             f"Weights: `{doc['weights']}` (trained on objects about {doc['fruit_px']:g} px across).", ""]
    for name in doc["scenes"]:
        lines += [f"## 3D, 3 views, sigma-weighted: `{name}`", "",
                  "| target (px) | found (seen in all views) | recall | false objects | assoc. precision | "
                  "position (cm) | size (%) | long axis, elongated (deg) |",
                  "|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for t, r in zip(doc["targets"], doc["scenes"][name]):
            lines.append(f"| {t:g} | {100 * r['found_all_views']:.1f} % | {100 * r['recall']:.1f} % | "
                         f"{r['false_objects']} | {r['association_precision']:.3f} | {r['position_cm']:.2f} | "
                         f"{r['size_percent']:.1f} | {r['long_axis_deg']:.1f} |")
        lines.append("")
    for name in doc["real"]:
        lines += [f"## Real photos: `{name}` (score >= 0.5, box IoU >= 0.5)", "",
                  "| target (px) | F1 | precision | recall | box AP50 | mean scale | s / image |",
                  "|---:|---:|---:|---:|---:|---:|---:|"]
        for t, r in zip(doc["targets"], doc["real"][name]):
            lines.append(f"| {t:g} | {100 * r['f1']:.1f} | {100 * r['precision']:.1f} | {100 * r['recall']:.1f} | "
                         f"{r['ap50']:.1f} | {r['mean_scale']:.2f} | {r['seconds_per_image']:.2f} |")
        lines.append("")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--weights", required=True, help="native-scale weights (.safetensors with its .json)")
    p.add_argument("--targets", type=positive_float, nargs="+",
                   help="candidate target diameters (px at the model input)")
    p.add_argument("--scenes", nargs="*", default=[], help="3-view scene sets (scripts/eval_3d.py --scenes)")
    p.add_argument("--real-set", action="append", default=[], help="a real split's annotations.json (repeatable)")
    p.add_argument("--out", help="output stem: writes OUT.json and OUT.md")
    p.add_argument("--threads", type=int, help="torch CPU threads of the 3D runs")
    p.add_argument("--write", type=positive_float, metavar="T",
                   help="store target_fruit_px = T in the weights' JSON (with OUT.json's table, if given)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def body() -> int:
        weights = Path(args.weights)
        config = config_path_for(weights)
        if not weights.is_file() or not config.is_file():
            raise InputError(str(weights), None, None, "no such weights file (or no .json beside it)")
        base = json.loads(config.read_text())
        if int(base["model"].get("image_size", 0)) > 0:
            raise InputError(str(config), "model", "image_size", "not a native-scale model (image_size > 0)")
        if args.write is not None and not args.targets:
            doc = json.loads(Path(args.out).with_suffix(".json").read_text()) if args.out else None
            base["model"]["target_fruit_px"] = float(args.write)
            base.setdefault("metadata", {})["target_fruit_px_calibration"] = {
                "target_fruit_px": float(args.write), "command": command_line(), "sweep": doc}
            atomic_write_json(config, base)
            print(f"target_fruit_px = {args.write:g} -> {config}")
            return 0
        if not args.targets or not args.out:
            raise InputError("command line", None, "--targets/--out",
                             "a sweep needs --targets and --out (or --write alone)")
        for s in args.scenes:
            if not (Path(s) / "annotations.json").is_file():
                raise InputError(s, None, None, "not a scene set (no annotations.json)")
        for r in args.real_set:
            if not Path(r).is_file():
                raise InputError(r, None, None, "no such annotations.json")
        doc = {"command": command_line(), "weights": str(weights), "fruit_px": float(base["model"]["fruit_px"]),
               "targets": list(args.targets), "scenes": {_set_name(Path(s)): [] for s in args.scenes},
               "real": {_set_name(Path(r)): [] for r in args.real_set}}
        with tempfile.TemporaryDirectory(prefix="target_px_") as tmp:
            for t in args.targets:
                work = Path(tmp) / f"t{t:g}"
                w = weights_with_target(weights, t, work)
                for s in args.scenes:
                    doc["scenes"][_set_name(Path(s))].append(scene_row(w, Path(s), work, args.threads))
                for r in args.real_set:
                    doc["real"][_set_name(Path(r))].append(real_row(w, Path(r), work))
                print(f"target {t:g}: done", file=sys.stderr)
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(out.with_suffix(".json"), doc)
        atomic_write_text(out.with_suffix(".md"), markdown(doc))
        print(markdown(doc))
        return 0

    return run_command("sweep_target_fruit_px", body, failures=(RuntimeError,))


if __name__ == "__main__":
    raise SystemExit(main())
