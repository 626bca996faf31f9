"""Evaluate Ellipse R-CNN weights on a COCO+ellipse test set: the paper's SOF (or SOE) table row,
the detector's speed and the calibration of its predicted sigma.

Usage::

    .venv/bin/python scripts/eval_detector.py --weights W.safetensors \
        --set data/fruit/test/annotations.json --preset sof --out results/detector_fruit

Writes ``OUT.json`` (everything) and ``OUT.md`` (the row beside the paper's).

* Predictions: :class:`detector.inference.EllipseDetector` on every image, in
  batches of ``--batch-size``; ``ms_per_image`` is the time inside ``predict``
  (resize, network, mapping back; image decoding excluded) over all images.
* Metrics: :func:`eval.metrics.compute_metrics` with the preset's ranges
  (``sof``: IoU 0.70:0.90, AP^Theta 45:5 step 10 deg at IoU 0.70; ``soe``: IoU
  0.75:0.95, AP^Theta 10:2, MR^Theta 5:1 at IoU 0.75).
* Sigma calibration: :func:`eval.detector_eval.sigma_calibration` (greedy match by
  score at ellipse IoU >= ``--calib-iou``, default 0.7).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

from detector.flip_tta import CLI_HELP as FLIP_TTA_HELP  # noqa: E402
from eval.detector_eval import command_line, sha256_prefix  # noqa: E402
from quadric_slam.errors import InputError  # noqa: E402
from quadric_slam.scene_io import atomic_write_json, atomic_write_text  # noqa: E402

from eval.table_rows import DATASETS, ROW_KEYS, row_by_key  # noqa: E402

def paper_row(preset: str, method: str) -> dict:
    """The paper's row of ``method`` in the preset's table (Table SOF "tab:ue" / SOE "tab:ellipse"),
    keyed as compute_metrics, percent."""
    spec = DATASETS[preset]  # a dataset's key is its metric preset's name
    return dict(zip(spec["columns"], spec["paper"][method]))


def paper_table(preset: str, method: str) -> str:
    return f"{DATASETS[preset]['table']}, {row_by_key(method).name} row"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--weights", required=True, help="Ellipse R-CNN weights (.safetensors with its .json)")
    p.add_argument("--set", required=True, help="COCO+ellipse annotations.json of the test set")
    p.add_argument("--preset", choices=sorted(DATASETS), default="sof",
                   help="the paper's ranges and table (default sof)")
    p.add_argument("--method", default="ellipse_rcnn", choices=[k for k in ROW_KEYS if k != "mask_rcnn_visible"],
                   help="the paper's row to compare with (default ellipse_rcnn)")
    p.add_argument("--out", required=True, help="output stem: writes OUT.json and OUT.md")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--device", default=None, help="cpu | cuda (default: cuda when available)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    p.add_argument("--max-images", type=int, default=None, help="only the first N images (smoke tests)")
    p.add_argument("--flip-tta", action="store_true", help=FLIP_TTA_HELP)
    p.add_argument("--calib-iou", type=float, default=0.7,
                   help="ellipse IoU for the sigma calibration match (default 0.7)")
    return p


def _f(x, spec=".1f") -> str:
    return "–" if x is None else format(x, spec)


def markdown(doc: dict) -> str:
    preset = doc["preset"]
    m, paper = doc["metrics"], doc["paper"]
    from eval.metrics import _header

    keys = list(paper) + [k for k in m if k not in paper]
    lines = [f"# {row_by_key(doc.get('method', 'ellipse_rcnn')).name} on {doc['set']} (preset {preset})", "",
             f"Command: `{doc['command']}`", "",
             f"Weights: `{doc['weights']}` (sha256 {doc['weights_sha256']}); {doc['n_images']} images, "
             f"{doc['n_ground_truth']} GT objects, {doc['n_predictions']} predictions; "
             f"{doc['ms_per_image']:.1f} ms/image on {doc['device']} (batch {doc['batch_size']}, inside predict).", "",
             f"## Paper comparison ({paper_table(preset, doc.get('method', 'ellipse_rcnn'))})", "",
             "| Method | " + " | ".join(_header(k) for k in paper) + " |",
             "|---|" + "|".join("---:" for _ in paper) + "|",
             "| ours | " + " | ".join(_f(m.get(k)) for k in paper) + " |",
             "| paper | " + " | ".join(_f(paper[k]) for k in paper) + " |", "",
             "AP higher is better, MR lower is better; percent. ★: mean over the preset's thresholds.", "",
             "## All metrics", "", "| metric | ours | paper |", "|---|---:|---:|"]
    lines += [f"| {_header(k)} (`{k}`) | {_f(m.get(k))} | {_f(paper.get(k))} |" for k in keys]
    c = doc["sigma_calibration"]
    ref = c["reference"]
    if c["n_with_sigma"] == 0:
        return "\n".join(lines + ["", "No sigma: this model predicts no uncertainty."]) + "\n"
    lines += ["", "## Sigma calibration", "",
              f"Predictions matched to GT greedily by score at ellipse IoU >= {c['iou']:g}: {c['n_matched']} pairs "
              f"({c['n_with_sigma']} with sigma). z = |error| / sigma per parameter (theta error modulo pi). "
              "The uncertainty head models each offset as a Laplace variable and reports its standard deviation "
              "(sqrt(2) x the Laplace scale) as the 1-sigma, so a calibrated head gives the Laplace column; "
              "the Gaussian column is for reference. Only matched pairs count, so the largest errors (IoU < the "
              "match IoU) are left out: the shares lean high.", "",
              "| parameter | n | within 1 sigma | within 2 sigma | median z | median abs error | median sigma |",
              "|---|---:|---:|---:|---:|---:|---:|"]
    for name, s in c["per_parameter"].items():
        unit = "rad" if name == "theta" else "px"
        lines.append(f"| {name} | {s['n']} | "
                     f"{_f(None if s['within_1sigma'] is None else 100 * s['within_1sigma'])} % | "
                     f"{_f(None if s['within_2sigma'] is None else 100 * s['within_2sigma'])} % | "
                     f"{_f(s['median_z'], '.3f')} | "
                     f"{_f(s['median_abs_error'], '.3g')} {unit} | {_f(s['median_sigma'], '.3g')} {unit} |")
    for dist in ("laplace", "gaussian"):
        r = ref[dist]
        lines.append(f"| *calibrated {dist}* | | {100 * r['within_1sigma']:.1f} % | {100 * r['within_2sigma']:.1f} % | "
                     f"{r['median_z']:.3f} | | |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    from detector.inference import EllipseDetector
    from eval.detector_eval import load_test_set, predict_set, preset_metrics, sigma_calibration
    from eval.metrics import PRESETS

    try:
        _, gt, records = load_test_set(args.set, args.max_images)
        det = EllipseDetector.load(args.weights, args.device)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    results, predict_s = predict_set(det, records, args.batch_size, flip=args.flip_tta)
    wall = time.perf_counter() - t0
    s = PRESETS[args.preset]
    metrics = preset_metrics(gt, results, args.preset)
    calib = sigma_calibration(gt, results, args.calib_iou)
    doc = {"command": command_line(), "weights": str(args.weights), "weights_sha256": sha256_prefix(args.weights),
           "weights_metadata": det.metadata, "set": str(args.set), "preset": args.preset, "preset_ranges": s,
           "n_images": len(records), "n_ground_truth": int(sum(len(v) for v in gt.ellipses.values())),
           "n_predictions": len(results), "device": str(det.device), "torch_threads": torch.get_num_threads(),
           "batch_size": args.batch_size, "ms_per_image": 1000.0 * predict_s / max(len(records), 1),
           "predict_wall_s_incl_decoding": wall, "metrics": metrics, "method": args.method, "flip_tta": args.flip_tta,
           "paper": paper_row(args.preset, args.method),
           "sigma_calibration": calib}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out.with_suffix(".json"), doc)
    atomic_write_text(out.with_suffix(".md"), markdown(doc))
    print(json.dumps({k: metrics.get(k) for k in doc["paper"]}, indent=1))
    print(f"{len(records)} images, {doc['ms_per_image']:.1f} ms/image; wrote {out.with_suffix('.json')}, "
          f"{out.with_suffix('.md')}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
