"""``python -m eval fddb-table {train,render,all}``: the paper's Table FDDB (``tab:fddb``), three rows
of 10-fold cross-validation on real faces, beside the paper's numbers.

Rows (:mod:`eval.table_rows`): Mask R-CNN+, Ellipse R-CNN- without R and Ellipse R-CNN- with R
(no occlusion head, no attention, classification on f_c: faces are not occluded by neighbours).
Each row and fold is one :func:`eval.fddb.cross_validate` run: train on the other nine folds,
evaluate AP^Theta_star / MR^Theta_star (angle error 10 deg down to 2 deg in steps of 2 deg, at
ellipse IoU 0.75) on the fold.

* ``train``: converts the ten folds once (images resized so the longer side is 256 px, as the
  paper does) into ``RUNS/PROFILE/fddb/data`` and runs every (fold, row) that has no
  ``RESULTS/PROFILE/fddb/ROW/folds/fold-XX/metrics.json`` yet (the record is kept in the
  repository, so finished folds survive a fresh machine; training runs and predictions stay in
  ``RUNS/PROFILE/fddb/ROW``), fold by fold (every row of fold 1, then of fold 2, ...), so an interrupted
  run leaves complete folds for every row; a rerun resumes the interrupted training from its
  checkpoint. ``--folds 1-5`` and ``--folds 6-10`` in two processes share the CPU's two cores.
* ``render``: ``RESULTS/PROFILE/fddb/table.md|json`` from whatever folds are done, the paper's
  rows beside ours, the gain of R per fold, the budget; and ``figure.png`` (faces with predicted
  and GT ellipses, faces cut by the image border first).
* ``all``: both.

Profiles (the same budget for every row):

* ``cpu``: what fits this project's 2-core CPU: AdamW (lr 1e-3, 20 warm-up iterations, divided
  by 10 at 75 % and 92 %), batch 4, ``FDDB_CPU_ITERS`` iterations per fold (about 600 images, a
  quarter of an epoch of the nine training folds).
* ``paper``: the paper's schedule (Sec. V-B), for a GPU: SGD with lr 1e-3 for 20,000 iterations,
  then 10,000 at 1e-4, batch 8.

Both start the ResNet+FPN backbone and the RPN from this project's shipped fruit detector
(``detector/weights/fruit.safetensors``, trained on rendered fruit and orchard photos, no faces),
as the paper starts from MS COCO weights; every head starts random. Augmentation: horizontal
flips, shifts up to 10 %, rotations up to 15 deg (faces are near upright; the paper says only
"flipping, shifting, and rotation at random").
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from quadric_slam.errors import InputError, run_command

from .fddb import parse_folds
from .table_rows import row_by_key

DEFAULT_FDDB = Path("../shared/data/real/fddb")
DEFAULT_RUNS = Path("runs/tables")
DEFAULT_RESULTS = Path("results/tables")
FDDB_ROWS = ("mask_rcnn_plus", "ellipse_rcnn_minus", "ellipse_rcnn_minus_r")
FDDB_IMAGE_SIZE = 256
FDDB_CPU_ITERS = 150
PRETRAINED = "detector/weights/fruit.safetensors"

#: The paper's Table FDDB, percent: per row (AP^Theta_star per fold F-1..F-10, average),
#: (MR^Theta_star per fold, average).
PAPER_FDDB = {
    "mask_rcnn_plus": ((59.0, 56.9, 60.0, 61.4, 56.7, 58.2, 59.3, 59.3, 55.1, 61.1, 58.7),
                       (21.2, 21.0, 18.5, 18.6, 17.6, 14.8, 20.0, 18.2, 22.2, 18.8, 19.1)),
    "ellipse_rcnn_minus": ((64.4, 65.1, 66.3, 67.5, 66.8, 67.6, 67.1, 66.5, 65.2, 66.9, 66.3),
                           (16.8, 15.9, 15.2, 14.5, 14.3, 13.7, 14.9, 14.5, 15.7, 15.2, 15.1)),
    "ellipse_rcnn_minus_r": ((68.7, 70.9, 71.4, 72.2, 72.7, 74.0, 73.0, 71.8, 71.9, 71.1, 71.8),
                             (11.2, 11.9, 11.1, 10.2, 10.6, 8.4, 9.6, 9.8, 11.5, 10.6, 10.5)),
}


def fddb_train_config(profile: str, key: str) -> dict:
    """The ``TrainConfig`` dict (``detector.config.TrainConfig.from_dict``) of one FDDB row."""
    row = row_by_key(key)
    if key not in FDDB_ROWS:
        raise ValueError(f"{key!r} is not a row of Table FDDB ({', '.join(FDDB_ROWS)})")
    model = {"image_size": FDDB_IMAGE_SIZE, "anchor_sizes": [[16], [32], [64], [128]],
             "box_batch_size_per_image": 64, "rpn_pre_nms_top_n_train": 300, "rpn_post_nms_top_n_train": 150,
             **row.model}
    common = {"augment": True, "flip_prob": 0.5, "rotation_prob": 0.5, "max_rotation_deg": 15.0,
              "max_shift_frac": 0.1, "seed": 0, "num_workers": 0, "amp": True, "cache_images": True,
              "val_every_iters": 1_000_000, "init_weights": PRETRAINED, "init_modules": ["backbone", "rpn"],
              "weight_decay": 1e-4, "grad_clip_norm": 10.0, "model": model}
    if profile == "cpu":
        sched = {"batch_size": 4, "optimizer": "adamw", "lr": 1e-3, "warmup_iters": 20, "warmup_factor": 0.01,
                 "lr_steps": [0.75, 0.92], "lr_gamma": 0.1, "max_iters": FDDB_CPU_ITERS, "checkpoint_every": 50,
                 "log_every": 10}
    elif profile == "paper":
        sched = {"batch_size": 8, "optimizer": "sgd", "lr": 1e-3, "momentum": 0.9, "warmup_iters": 500,
                 "warmup_factor": 0.001, "lr_steps": [20000 / 30000], "lr_gamma": 0.1, "max_iters": 30000,
                 "checkpoint_every": 1000, "log_every": 50}
    else:
        raise ValueError(f"unknown profile {profile!r} (cpu or paper)")
    return {**common, **sched}


def row_dir(runs: Path, profile: str, key: str) -> Path:
    return runs / profile / "fddb" / key


def data_dir(runs: Path, profile: str) -> Path:
    return runs / profile / "fddb" / "data"


def record_dir(results: Path, profile: str, key: str) -> Path:
    """Where a row's record lives (kept in the repository): ``cv_config.json``, ``folds/fold-XX/metrics.json``."""
    return results / profile / "fddb" / key


def train_rows(fddb: Path, runs: Path, results: Path, profile: str, keys: list[str], folds: list[int],
               device: str | None = None, progress: bool = False) -> None:
    """Cross-validate every (fold, row) of ``folds`` x ``keys`` whose ``metrics.json`` is not in
    ``results`` yet, fold by fold; the training runs and predictions go under ``runs``."""
    from detector.config import TrainConfig

    from .fddb import cross_validate

    configs = {k: TrainConfig.from_dict(fddb_train_config(profile, k)) for k in keys}
    for fold in folds:
        for key in keys:
            print(f"[fddb] fold {fold}, {key}", file=sys.stderr, flush=True)
            cross_validate(fddb / "originalPics", fddb / "FDDB-folds", row_dir(runs, profile, key), configs[key],
                           [fold], device=device, progress=progress, data_dir=data_dir(runs, profile),
                           results_dir=record_dir(results, profile, key))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m eval fddb-table", description=__doc__.split("\n")[0])
    p.add_argument("command", choices=("train", "render", "all"),
                   help="train: cross-validate the rows; render: table and figure; all: both")
    p.add_argument("--profile", default="cpu", choices=("cpu", "paper"),
                   help="training budget: cpu (this machine) or paper (the paper's schedule, for a GPU)")
    p.add_argument("--fddb", type=Path, default=DEFAULT_FDDB,
                   help="FDDB folder with FDDB-folds/ and originalPics/ (default: ../shared/data/real/fddb)")
    p.add_argument("--rows", default=",".join(FDDB_ROWS), help=f"comma list of rows (default: {','.join(FDDB_ROWS)})")
    p.add_argument("--folds", default=None, help="folds to train, e.g. 1-5 or 1,3 (default: all ten)")
    p.add_argument("--runs", type=Path, default=DEFAULT_RUNS, help="training runs folder (default: runs/tables)")
    p.add_argument("--results", type=Path, default=DEFAULT_RESULTS,
                   help="results folder (default: results/tables); the table goes to RESULTS/PROFILE/fddb/")
    p.add_argument("--device", default=None, help="cpu or cuda (default: cuda when available)")
    p.add_argument("--progress", action="store_true", help="progress bars while training")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def body() -> int:
        keys = [k.strip() for k in args.rows.split(",") if k.strip()]
        bad = [k for k in keys if k not in FDDB_ROWS]
        if bad or not keys:
            raise InputError("command line", "--rows", None,
                             f"rows of Table FDDB are {', '.join(FDDB_ROWS)}, got {args.rows!r}")
        folds = parse_folds(args.folds)
        if args.command in ("train", "all"):
            train_rows(args.fddb, args.runs, args.results, args.profile, keys, folds, args.device, args.progress)
        if args.command in ("render", "all"):
            from .fddb_render import render_table

            out = render_table(args.runs, args.results, args.profile)
            print(f"wrote {out}")
        return 0

    return run_command("python -m eval fddb-table", body, failures=(RuntimeError,))


if __name__ == "__main__":
    sys.exit(main())
