"""Fit a second-stage head of an Ellipse R-CNN on its frozen features: the re-scorer (detector.rescoring)
or, with ``--head refiner``, the refinement of the final ellipses (detector.ellipse_refinement).

    .venv/bin/python scripts/fit_rescorer.py --weights detector/weights/fruit.safetensors \
        --train-set data/fruit/train/annotations.json --train-set data/fruit_dr/train/annotations.json \
        --train-set ../shared/data/real/acfr_apples/train/annotations.json \
        --train-set ../shared/data/real/pear640/train/annotations.json \
        --out runs/rescorer/fruit.safetensors [--jitters 1,0,3] [--epochs 3] [--cache-dir runs/rescorer/cache] \
        [--eval-set ../shared/data/real/acfr_apples/val/annotations.json ...]

Each training image is run through the frozen detector at the scale that brings its median object to
the model's ``fruit_px``, times each of ``--jitters`` (0: one drawn log-uniformly from [0.7, 1.4]; a
set given as ``ANNOTATIONS@1,0`` uses its own); its final detections (with the model's ellipse
refiner, if it has one: the ellipses the evaluation sees), labelled as the evaluation matches them,
train a fresh :class:`detector.heads.RescoringHead` (each set carrying the same total weight, or those
of ``--set-weights``). The output is the input model with ``rescoring_head`` on and the fitted head;
every other tensor and the rest of its config are kept (recalibrate its scores afterwards: ``python -m
eval calibrate-scores``). ``--cache-dir`` keeps each set's collected detections (one file per set and
jitter, keyed by the weights), so sets can be collected by separate processes (``--collect-only``) and
a refit is quick. Use training sets only: validation splits judge the result; ``--eval-set`` prints,
per validation set (at jitter 1), the detection AP at IoU 0.5 and the best F1 before and after (for
the refiner: the median centre error over the GT's radius and the mean ellipse-box IoU of the
detections with a target, before and after).

``--head refiner`` fits a fresh :class:`detector.heads.EllipseRefinerHead` on the detections with a
refinement target (a GT ellipse at box IoU >= 0.4) and writes the model with ``ellipse_refiner_head``
on; the re-scorer, if any, is kept. The refiner learns from the ellipse head's own ellipses (collected
with the refiner off), the re-scorer from the refined ones: a model with a refiner has separate cache
files for the two.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from detector.dataset import read_ellipse_coco  # noqa: E402
from detector.ellipse_refinement import (CORRECTION_SCALES, code_ellipses, fit_refiner, refine_ellipses,  # noqa: E402
                                         sample_box_iou, target_ellipses)
from quadric_slam.detection_metrics import paired_box_iou  # noqa: E402
from quadric_slam.ellipse import ellipse_bbox  # noqa: E402
from detector.heads import EllipseRefinerHead, RescoringHead  # noqa: E402
from detector.rescoring import RescoringSamples, collect_samples, fit_rescorer  # noqa: E402
from detector.set_weights import parse_set_weights  # noqa: E402
from detector.weights_io import build_model_from_weights, load_weights, save_weights  # noqa: E402
from quadric_slam.detection_metrics import average_precision  # noqa: E402
from quadric_slam.errors import InputError, run_command  # noqa: E402
from quadric_slam.scene_io import file_sha256  # noqa: E402

#: the state-dict prefix and the config switch of each head
HEADS = {"rescorer": ("roi_heads.rescorer", "rescoring_head"), "refiner": ("roi_heads.refiner", "ellipse_refiner_head")}
#: bumped when the collected samples gain fields, so older cache files are not read
CACHE_VERSION = 4


def parse_jitters(text: str) -> tuple[float, ...]:
    try:
        out = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise InputError("--jitters", None, None, f"expected comma-separated numbers, got {text!r}") from None
    if not out or any(not (j == 0 or 0.1 <= j <= 10) for j in out):
        raise InputError("--jitters", None, None, f"each jitter must be 0 (random) or in [0.1, 10], got {text!r}")
    return out


def parse_train_set(text: str) -> tuple[str, tuple[float, ...] | None]:
    """``--train-set ANNOTATIONS[@JITTERS]``: the path and its own jitters (None: ``--jitters``)."""
    path, sep, jit = text.rpartition("@")
    if not sep or not jit or any(c not in "0123456789.," for c in jit):
        return text, None
    return path, parse_jitters(jit)


def samples_for(model, path: str, fruit_px: float, jitters: tuple[float, ...], max_images: int | None,
                cache_dir: Path | None, weights_sha: str) -> RescoringSamples:
    """One set's samples at each jitter, each from ``cache_dir`` when collected before with the same
    weights, set, jitter, place in the list (a random jitter draws from a seed of its place) and
    refiner (on or off in ``model``)."""
    where = Path(path).resolve().parent
    records = None
    parts = []
    refined = model.roi_heads.refiner is not None
    for k, jitter in enumerate(jitters):
        key = hashlib.sha256(f"v{CACHE_VERSION}|{weights_sha}|{Path(path).resolve()}|{jitter}|{k}|{max_images}"
                             f"|refined{refined}".encode()).hexdigest()
        cached = cache_dir / f"{where.parent.name}_{where.name}_j{jitter:g}_{key[:12]}.pt" if cache_dir else None
        if cached is not None and cached.exists():
            parts.append(RescoringSamples(**torch.load(cached)))
            continue
        if records is None:
            records = read_ellipse_coco(path, require_ellipse=False)[:max_images]
        samples = collect_samples(model, records, fruit_px, (jitter,), np.random.default_rng(k))
        if cached is not None:
            cache_dir.mkdir(parents=True, exist_ok=True)
            tmp = cached.with_suffix(".tmp")
            torch.save(dataclasses.asdict(samples), tmp)
            tmp.replace(cached)
        parts.append(samples)
    return RescoringSamples(torch.cat([p.inputs for p in parts]), torch.cat([p.base_logits for p in parts]),
                            torch.cat([p.labels for p in parts]), sum(p.n_gt for p in parts),
                            torch.cat([p.codes for p in parts]), torch.cat([p.targets for p in parts]),
                            torch.cat([p.gt_radii for p in parts]))


def refinement_rows(s: RescoringSamples, min_iou: float = 0.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor,
                                                                        torch.Tensor]:
    """The samples' rows with a refinement target whose ellipse's box overlaps the target ellipse's box
    at least ``min_iou`` (:func:`detector.ellipse_refinement.sample_box_iou`): inputs, codes, targets
    and GT radius over Q_l."""
    has = torch.isfinite(s.targets[:, :4]).all(dim=1)
    if min_iou > 0 and bool(has.any()):
        idx = torch.nonzero(has)[:, 0]
        good = torch.from_numpy(sample_box_iou(s.codes[idx], s.targets[idx]) >= min_iou)
        has = torch.zeros_like(has)
        has[idx[good]] = True
    return s.inputs[has], s.codes[has], s.targets[has], s.gt_radii[has]


def refinement_summary(head: EllipseRefinerHead, s: RescoringSamples) -> str:
    """Median centre error over the GT radius and the mean box IoU of the ellipses, before and after."""
    x, code, t, r = refinement_rows(s)
    if not len(t):
        return "no detection with a target"
    with torch.no_grad():
        o = torch.cat([head(x[i:i + 1024].float(), code[i:i + 1024]) for i in range(0, len(t), 1024)])
    # in the frame of Q (centre 0, side 1): the predicted ellipse from its code, the GT from the target
    pred = code_ellipses(code)
    after = refine_ellipses(pred, torch.tensor([[0.0, 0.0, 1.0]]).expand(len(t), 3), o)
    gt = target_ellipses(code, t)
    err0 = (torch.linalg.norm(pred[:, :2] - gt[:, :2], dim=1) / r).median().item()
    err1 = (torch.linalg.norm(after[:, :2] - gt[:, :2], dim=1) / r).median().item()
    gt_box = ellipse_bbox(gt.numpy())
    iou0 = float(np.mean(paired_box_iou(ellipse_bbox(pred.numpy()), gt_box)))
    iou1 = float(np.mean(paired_box_iou(ellipse_bbox(after.numpy()), gt_box)))
    text = (f"{len(t)} detections with a target: median centre error / radius {err0:.4f} -> {err1:.4f}, "
            f"mean box IoU {iou0:.4f} -> {iou1:.4f}")
    elongated = torch.isfinite(t[:, 4])
    if elongated.any():
        # the axis angle of the GT, modulo pi (the target turns the predicted axes onto it)
        gt_theta = pred[elongated, 4] + t[elongated, 4] * CORRECTION_SCALES[4]

        def mean_turn_deg(theta: torch.Tensor) -> float:
            return float(np.degrees((torch.remainder(gt_theta - theta + np.pi / 2, np.pi) - np.pi / 2).abs().mean()))

        text += (f", mean angle error of the {int(elongated.sum())} elongated {mean_turn_deg(pred[elongated, 4]):.1f}"
                 f" -> {mean_turn_deg(after[elongated, 4]):.1f} deg")
    return text


def ranking_summary(scores: np.ndarray, labels: np.ndarray, n_gt: int) -> str:
    """AP at IoU 0.5 and the best F1 over score thresholds (both in percent) of pooled detections."""
    order = np.argsort(-scores, kind="mergesort")
    tp = np.cumsum(labels[order])
    precision = tp / np.arange(1, len(tp) + 1)
    recall = tp / max(n_gt, 1)
    f1 = np.where(tp > 0, 2 * precision * recall / np.maximum(precision + recall, 1e-12), 0.0)
    best = int(np.argmax(f1)) if len(f1) else 0
    ap = 100 * average_precision(scores, labels, n_gt)
    thr = float(scores[order][best]) if len(f1) else float("nan")
    return f"AP50 {ap:.1f}, best F1 {100 * (f1[best] if len(f1) else 0):.1f} (score >= {thr:.2f})"


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(max(1, args.threads))
    torch.manual_seed(args.seed)
    jitters = parse_jitters(args.jitters)
    train_sets = [parse_train_set(t) for t in args.train_set]
    set_weights = parse_set_weights(args.set_weights, len(args.train_set))  # checked before the long collection
    weights = load_weights(args.weights)
    config = weights.config
    if config.image_size != 0:
        raise InputError(str(args.weights), None, "model.image_size", "the re-scorer is fitted on native-scale models")
    model, _, _ = build_model_from_weights(args.weights)
    model = model.float().eval()
    model.roi_heads.rescorer = None  # the base logits and the labels come from the classifier alone
    if args.head == "refiner":
        model.roi_heads.refiner = None  # its samples are the ellipse head's own ellipses
    # (a re-scorer's labels come from the final ellipses, refined where the model has a refiner)
    sha = file_sha256(args.weights)
    cache = Path(args.cache_dir) if args.cache_dir else None
    fruit_px = float(config.fruit_px)
    sets = []
    for path, set_jitters in train_sets:
        s = samples_for(model, path, fruit_px, set_jitters or jitters, args.max_images, cache, sha)
        print(f"{path}: {len(s.labels)} detections, {int(s.labels.sum())} true, {s.n_gt} objects", file=sys.stderr)
        sets.append(s)
    if args.collect_only:
        return 0
    prefix, switch = HEADS[args.head]
    if args.head == "refiner":
        head = EllipseRefinerHead(config.fpn_channels)
        rows = [r for r in (refinement_rows(s, args.min_iou)[:3] for s in sets) if len(r[2])]
        if not rows:
            raise InputError(", ".join(args.train_set), None, None,
                             "no detection overlaps a GT ellipse enough to be a refinement sample")
        losses = fit_refiner(head, rows, epochs=args.epochs, lr=args.lr, seed=args.seed)
        n_fit = int(sum(len(r[2]) for r in rows))
    else:
        head = RescoringHead(config.fpn_channels)
        losses = fit_rescorer(head, sets, epochs=args.epochs, lr=args.lr, seed=args.seed,
                              set_weights=set_weights)
        n_fit = int(sum(len(s.labels) for s in sets))
    print("epoch losses: " + ", ".join(f"{v:.4f}" for v in losses), file=sys.stderr)
    state = {k: v for k, v in weights.state_dict.items() if not k.startswith(prefix + ".")}
    dtype = state["roi_heads.ellipse_head.cls_score.weight"].dtype
    for k, v in head.state_dict().items():
        state[f"{prefix}.{k}"] = v.to(dtype) if v.is_floating_point() else v
    new_config = dataclasses.replace(config, **{switch: True})
    meta = {**weights.metadata, f"{args.head}_fit": {
        "from": str(args.weights), "from_sha256": sha, "train_sets": list(args.train_set),
        "detections": n_fit, "jitters": list(jitters), "epochs": args.epochs,
        **({"min_iou": args.min_iou} if args.head == "refiner" else
           {"set_weights": set_weights}),
        "lr": args.lr, "seed": args.seed, "epoch_losses": [round(v, 5) for v in losses],
        "command": "python scripts/fit_rescorer.py " + " ".join(sys.argv[1:])}}
    save_weights(args.out, state, new_config, meta)
    print(f"wrote {args.out} ({args.head} fitted on {n_fit} detections)")
    for path in args.eval_set or []:
        s = samples_for(model, path, fruit_px, (1.0,), args.max_images, cache, sha)
        if args.head == "refiner":
            print(f"{path}: {refinement_summary(head, s)}")
            continue
        labels = s.labels.numpy()
        with torch.no_grad():
            after = torch.sigmoid(s.base_logits + head(s.inputs.float())).numpy()
        before = torch.sigmoid(s.base_logits).numpy()
        print(f"{path}: before: {ranking_summary(before, labels, s.n_gt)}; "
              f"after: {ranking_summary(after, labels, s.n_gt)}")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--weights", required=True, help="a native-scale Ellipse R-CNN weights file")
    p.add_argument("--head", choices=sorted(HEADS), default="rescorer", help="which head to fit (default rescorer)")
    p.add_argument("--train-set", action="append", required=True,
                   help="COCO+ellipse annotations (repeatable); ANNOTATIONS@1,0 gives that set its own --jitters")
    p.add_argument("--out", help="the weights file to write (with its .json)")
    p.add_argument("--jitters", default="1,0,3",
                   help="scale jitters per image, 0 = random in [0.7, 1.4] (default 1,0,3)")
    p.add_argument("--epochs", type=int, default=3, help="passes over the detections (default 3)")
    p.add_argument("--min-iou", type=float, default=0.6,
                   help="refiner: fit on the detections whose ellipse's box overlaps its target's at least this "
                        "much (default 0.6; the corrections of good detections are what the pipeline keeps)")
    p.add_argument("--set-weights", help="re-scorer: the relative total weight of each --train-set in the loss, "
                                          "comma-separated in their order (default: all the same)")
    p.add_argument("--lr", type=float, default=1e-3, help="AdamW learning rate (default 1e-3)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cache-dir", help="keep each set's collected detections here")
    p.add_argument("--collect-only", action="store_true", help="collect (into --cache-dir) and stop")
    p.add_argument("--eval-set", action="append", default=None, help="validation annotations to report on")
    p.add_argument("--max-images", type=int, default=None, help="use at most this many images of each set")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    args = p.parse_args(argv)
    if not args.collect_only and not args.out:
        p.error("--out is required unless --collect-only")
    if args.collect_only and not args.cache_dir:
        p.error("--collect-only needs --cache-dir")
    return run_command("fit_rescorer", lambda: run(args), error_prefix="fit_rescorer: error: ")


if __name__ == "__main__":
    raise SystemExit(main())
