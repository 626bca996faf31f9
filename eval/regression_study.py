"""The regression-strategy study of the paper's Fig. 7 (``python -m eval regression-study``).

Five ellipse-regression strategies, trained and tested on unoccluded (1) and on occluded (2)
ellipses. Fig. 7 itself is missing from the paper source; its caption defines the strategies and
we read them as cumulative steps, each adding one thing to the one before:

* (a) the rectangular feature region (the visible box) resized to a square, five offsets
  (Eq. 6), no angle rectification, no feature-region refinement;
* (b) the extended square Q instead (Sec. IV-A), still without rectification;
* (c) with the angle rectification of Eq. 10, five offsets, no refinement;
* (d) with feature-region refinement (Sec. IV-C);
* (e) with the visibility scale delta_s (the six offsets of Eq. 7): the paper's regressor.

Every strategy is Ellipse R-CNN without the occlusion head, attention or concatenation (the
study is about the regressor alone), on the same budget. Data: ``data/soe_separated``
(``python -m eval generate-soe --layout separated``, 1-4 disjoint ellipses, r_o = 1) and the
SOE set (``data/soe``, r_o in [0.3, 0.6]).

Evaluation: each GT ellipse takes the unmatched prediction whose visible box overlaps its
visible box most (IoU >= ``MATCH_IOU``, greedily by score), so the regressor is judged on the
objects the detector found, whatever its ellipse. Per strategy and data set: the median angle
error, the median relative errors of the axes ``|a - a*| / a*`` and ``|b - b*| / b*``, the share
of angle errors over 10 degrees, and AP★ of the SOE preset; the plot shows sin and cos of the
predicted angle against the GT angle, and the relative axis errors, as Fig. 7 does.

Steps: ``train`` (resumable, one run at a time), ``evaluate``, ``render``, ``all``; writes
``results/regression_study.{json,md,png}``.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from quadric_slam.ellipse import abs_angle_difference, normalize_ellipses
from quadric_slam.errors import InputError, run_command
from quadric_slam.scene_io import atomic_write_json, atomic_write_text

from .table_rows import _COMMON, _LEAN_MODEL

#: Training iterations of every strategy, per profile and data set (as eval.tables: cpu fits this
#: machine). The occluded SOE set learns far slower: at 300 iterations no strategy reached AP_star 1 %.
STUDY_ITERS = {"cpu": {"unoccluded": 300, "occluded": 800}, "paper": {"unoccluded": 20000, "occluded": 20000}}
MATCH_IOU = 0.5
TEST_IMAGES = 300

_BASE = {"occlusion_head": False, "attention": False, "concat_ellipse_features": False}
STRATEGIES = {
    "a": ("resized box, 5 offsets, no rectification, no refinement",
          {"feature_region": "resized_box", "visibility_scale": False, "angle_rectification": False,
           "refine_region": False}),
    "b": ("extended square, 5 offsets, no rectification, no refinement",
          {"visibility_scale": False, "angle_rectification": False, "refine_region": False}),
    "c": ("extended square, 5 offsets, rectification, no refinement",
          {"visibility_scale": False, "refine_region": False}),
    "d": ("extended square, 5 offsets, rectification, refinement", {"visibility_scale": False}),
    "e": ("extended square, 6 offsets (delta_s), rectification, refinement (ours)", {}),
}
DATA = {"unoccluded": "data/soe_separated", "occluded": "data/soe"}


def study_train_config(strategy: str, iters: int = STUDY_ITERS["cpu"]["unoccluded"]) -> dict:
    """TrainConfig dict of one strategy (the tables' cpu schedule at ``iters`` iterations)."""
    sched = {"optimizer": "adamw", "lr": 1e-3, "weight_decay": 1e-4, "warmup_iters": 50, "warmup_factor": 0.01,
             "lr_steps": [0.75, 0.92], "lr_gamma": 0.1, "max_iters": iters, "grad_clip_norm": 10.0,
             "val_every_iters": 0, "val_every_epochs": 1000, "checkpoint_every": 100, "cache_images": False}
    return {**_COMMON, **sched, "model": {**_LEAN_MODEL, **_BASE, **STRATEGIES[strategy][1]}}


def _iterations_text(iterations) -> str:
    """The budget as text: "300 iterations", or "300 iterations (unoccluded); 800 iterations (occluded)"."""
    if isinstance(iterations, int):
        return f"{iterations} iterations"
    if len(set(iterations.values())) == 1:
        return f"{next(iter(iterations.values()))} iterations"
    return "; ".join(f"{n} iterations ({d})" for d, n in iterations.items())


def _xyxy(bbox) -> list[float]:
    x, y, w, h = (float(v) for v in bbox)
    return [x, y, x + w, y + h]


def _by_image(items: list[dict]) -> dict:
    out: dict = {}
    for it in items:
        out.setdefault(it["image_id"], []).append(it)
    return out


def matched_errors(annotations: list[dict], results: list[dict]) -> dict[str, np.ndarray]:
    """Per matched GT object (COCO ``annotations`` with visible ``bbox`` and whole ``ellipse``): the
    GT angle, the predicted angle (rad) and the relative errors of a and b; each GT, best-covered
    first, takes the highest-scoring free prediction whose visible box has IoU >= MATCH_IOU with its
    visible box."""
    from quadric_slam.detection_metrics import box_iou_matrix

    gts, preds = _by_image(annotations), _by_image(results)
    out: dict[str, list] = {"gt_theta": [], "pred_theta": [], "rel_a": [], "rel_b": []}
    for iid, anns in gts.items():
        if iid not in preds:
            continue
        g = normalize_ellipses(np.array([a["ellipse"] for a in anns], float).reshape(-1, 5))
        gb = np.array([_xyxy(a["bbox"]) for a in anns], float)
        pe = normalize_ellipses(np.array([r["ellipse"] for r in preds[iid]], float).reshape(-1, 5))
        pb = np.array([_xyxy(r["bbox"]) for r in preds[iid]], float)
        sc = np.array([r["score"] for r in preds[iid]], float)
        iou = box_iou_matrix(pb, gb)
        taken = np.zeros(len(pb), bool)
        for gi in np.argsort(-iou.max(axis=0), kind="stable"):
            cand = np.where(~taken & (iou[:, gi] >= MATCH_IOU))[0]
            if len(cand) == 0:
                continue
            p = cand[np.argmax(sc[cand])]
            taken[p] = True
            out["gt_theta"].append(g[gi, 4])
            out["pred_theta"].append(pe[p, 4])
            out["rel_a"].append(abs(pe[p, 2] - g[gi, 2]) / g[gi, 2])
            out["rel_b"].append(abs(pe[p, 3] - g[gi, 3]) / g[gi, 3])
    return {k: np.asarray(v, float) for k, v in out.items()}


def summarise(err: dict[str, np.ndarray], n_gt: int) -> dict:
    d = np.degrees(abs_angle_difference(err["pred_theta"], err["gt_theta"])) if len(err["gt_theta"]) else np.zeros(0)
    med = (lambda x: float(np.median(x)) if len(x) else None)
    return {"n_matched": int(len(d)), "n_gt": int(n_gt), "median_angle_error_deg": med(d),
            "share_angle_error_over_10deg": float(np.mean(d > 10)) if len(d) else None,
            "median_rel_error_a": med(err["rel_a"]), "median_rel_error_b": med(err["rel_b"])}


def evaluate_study(runs: Path, out: Path, iters: dict[str, int] = STUDY_ITERS["cpu"], test_images: int = TEST_IMAGES,
                   strategies: list[str] | None = None) -> dict:
    from detector.inference import EllipseDetector

    from .detector_eval import load_test_set, predict_set, preset_metrics, sha256_prefix

    strategies = list(STRATEGIES) if strategies is None else strategies
    doc = {"iterations": iters, "match_iou": MATCH_IOU, "test_images": test_images,
           "strategies": {k: v[0] for k, v in STRATEGIES.items()}, "results": {}, "samples": {}}
    for data_name, folder in DATA.items():
        set_path = Path(folder) / "test" / "annotations.json"
        raw, gt, records = load_test_set(set_path, test_images)
        n_gt = int(sum(len(v) for v in gt.ellipses.values()))
        for key in strategies:
            weights = runs / data_name / key / "model.safetensors"
            if not weights.is_file():
                print(f"[study] {data_name}/{key}: not trained, skipped", flush=True)
                continue
            det = EllipseDetector.load(weights)
            results, _ = predict_set(det, records, 8)
            err = matched_errors(raw["annotations"], results)
            m = preset_metrics(gt, results, "soe", box_iou_range=None)
            summary = summarise(err, n_gt)
            summary.update({"AP_star": m["AP_star"], "AP@0.75": m["AP@0.75"], "AP_theta_star": m["AP_theta_star"],
                            "weights_sha256": sha256_prefix(weights)})
            doc["results"].setdefault(data_name, {})[key] = summary
            doc["samples"].setdefault(data_name, {})[key] = {k: [round(float(x), 4) for x in v] for k, v in err.items()}
            print(f"[study] {data_name}/{key}: {summary}", flush=True)
    atomic_write_json(out.with_suffix(".json"), doc)
    return doc


def render_study(doc: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k in STRATEGIES if any(k in doc["samples"][d] for d in doc["samples"])]
    datas = [d for d in DATA if d in doc["samples"]]
    fig, axes = plt.subplots(2 * len(datas), len(keys), figsize=(3.0 * len(keys), 2.6 * 2 * len(datas)),
                             squeeze=False, sharex=True)
    for r, data_name in enumerate(datas):
        for c, key in enumerate(keys):
            ax_angle, ax_axes = axes[2 * r, c], axes[2 * r + 1, c]
            smp = doc["samples"][data_name].get(key)
            if smp is None:
                ax_angle.set_axis_off()
                ax_axes.set_axis_off()
                continue
            gt, pr = np.degrees(smp["gt_theta"]), np.asarray(smp["pred_theta"])
            order = np.argsort(gt)
            grid = np.linspace(-90, 90, 181)
            ax_angle.plot(grid, np.sin(np.radians(grid)), color="tab:blue", lw=0.8, alpha=0.6)
            ax_angle.plot(grid, np.cos(np.radians(grid)), color="tab:orange", lw=0.8, alpha=0.6)
            ax_angle.scatter(gt[order], np.sin(pr[order]), s=2, color="tab:blue", label="sin Θ")
            ax_angle.scatter(gt[order], np.cos(pr[order]), s=2, color="tab:orange", label="cos Θ")
            ax_angle.set_ylim(-1.1, 1.1)
            ax_axes.scatter(gt, smp["rel_a"], s=2, color="tab:green", label="|Δa|/a")
            ax_axes.scatter(gt, smp["rel_b"], s=2, color="tab:pink", label="|Δb|/b")
            ax_axes.set_ylim(0, 1.0)
            res = doc["results"][data_name][key]
            med = res["median_angle_error_deg"]
            ax_angle.set_title(f"({key}) {data_name}\nmedian |ΔΘ| " + ("–" if med is None else f"{med:.1f}°"),
                               fontsize=8)
            if r == len(datas) - 1:
                ax_axes.set_xlabel("GT angle Θ (deg)")
            if c == 0:
                ax_angle.set_ylabel("predicted sin/cos Θ")
                ax_axes.set_ylabel("relative axis error")
                ax_angle.legend(fontsize=6, loc="lower left", markerscale=3)
                ax_axes.legend(fontsize=6, loc="upper left", markerscale=3)
    fig.suptitle("Fig. 7 study: regression strategies (a)-(e); lines: the GT sin/cos", fontsize=9)
    fig.tight_layout()
    tmp = out.with_name(out.stem + ".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(out.with_suffix(".png"))

    lines = ["# Fig. 7 study: ellipse-regression strategies", "",
             "Command: `make tables` (or `python -m eval regression-study all`). "
             f"Every strategy: {_iterations_text(doc['iterations'])} of batch 8 from random initialisation "
             f"(the tables' cpu schedule); tested on the first {doc['test_images']} test images of each set; "
             f"GT matched to the prediction whose visible box overlaps most (box IoU >= {doc['match_iou']}).", "",
             "| strategy | | data | matched / GT | median angle error (deg) | angle error > 10° "
             "| median rel. error a | median rel. error b | AP<sub>★</sub> (SOE preset) "
             "| AP<sup>Θ</sup><sub>★</sub> |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    fmt = (lambda x, spec=".1f": "–" if x is None else format(x, spec))
    for data_name in datas:
        for key in keys:
            res = doc["results"][data_name].get(key)
            if res is None:
                continue
            share = res["share_angle_error_over_10deg"]
            lines.append(f"| ({key}) | {STRATEGIES[key][0]} | {data_name} | {res['n_matched']} / {res['n_gt']} | "
                         f"{fmt(res['median_angle_error_deg'])} | {fmt(None if share is None else 100 * share)} % | "
                         f"{fmt(res['median_rel_error_a'], '.3f')} | {fmt(res['median_rel_error_b'], '.3f')} | "
                         f"{fmt(res['AP_star'])} | {fmt(res['AP_theta_star'])} |")
    lines += ["", f"![Fig. 7 study]({out.with_suffix('.png').name})", ""]
    atomic_write_text(out.with_suffix(".md"), "\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m eval regression-study", description=__doc__.split("\n\n")[0])
    ap.add_argument("step", choices=("train", "evaluate", "render", "all"),
                    help="train the five strategies, evaluate them, render the figure, or all three in order")
    ap.add_argument("--profile", default="cpu", choices=tuple(STUDY_ITERS),
                    help="iterations per strategy: " + ", ".join(f"{k} {v}" for k, v in STUDY_ITERS.items()))
    ap.add_argument("--runs", default=None, help="run folders (default runs/regression_study/PROFILE)")
    ap.add_argument("--out", default=None,
                    help="output stem (.json, .md, .png; default results/tables/PROFILE/regression_study)")
    ap.add_argument("--iters", type=int, default=None,
                    help="training iterations per strategy on both sets (default: the profile's, per set)")
    ap.add_argument("--strategies", default="abcde", help="which of a-e (default all)")
    ap.add_argument("--test-images", type=int, default=TEST_IMAGES, help="test images per set")
    args = ap.parse_args(argv)
    runs = Path(args.runs or f"runs/regression_study/{args.profile}")
    out = Path(args.out or f"results/tables/{args.profile}/regression_study")
    iters = {d: args.iters for d in DATA} if args.iters else STUDY_ITERS[args.profile]
    strategies = [k for k in STRATEGIES if k in args.strategies]
    if not strategies or min(iters.values()) < 1 or args.test_images < 1:
        ap.error("--strategies needs some of a-e; --iters and --test-images must be >= 1")

    def body() -> int:
        for data_name, folder in DATA.items():
            for split in ("train", "test"):
                if not (Path(folder) / split / "annotations.json").is_file():
                    layout = "separated" if data_name == "unoccluded" else "occluded"
                    raise InputError(str(Path(folder) / split / "annotations.json"), None, None,
                                     f"no such file (python -m eval generate-soe --layout {layout} --out {folder})")
        if args.step in ("train", "all"):
            from .tables import train_runs

            jobs = [(f"study {d}/{k}", runs / d / k, study_train_config(k, iters[d]), Path(DATA[d]))
                    for d in DATA for k in strategies]
            rc = train_runs(jobs)
            if rc:
                return rc
        if args.step in ("evaluate", "all"):
            doc = evaluate_study(runs, out, iters, args.test_images, strategies)
        else:
            doc = None
        if args.step in ("render", "all"):
            if doc is None:
                doc = json.loads(out.with_suffix(".json").read_text())
            render_study(doc, out)
        return 0

    return run_command("python -m eval regression-study", body)


if __name__ == "__main__":
    sys.exit(main())
