"""``python -m eval tables {train,evaluate,render,all}``: every row of the paper's 2D tables,
trained and evaluated in this project on the same data with the same budget, beside the paper.

* ``train``: for each row (:mod:`eval.table_rows`) writes its training config to
  ``RUNS/PROFILE/DATASET/ROW/train_config.json`` and runs ``python -m detector train`` on it (under
  ``torchrun --nproc_per_node N`` when ``--nproc N`` > 1). Resumable: a row with weights is
  skipped, a row with a checkpoint resumes exactly; one row at a time, so that an interruption
  loses at most ``checkpoint_every`` iterations of one row.
* ``evaluate``: runs each trained row on the dataset's test split
  (:func:`eval.detector_eval.predict_set`) and writes its metrics
  (:func:`eval.metrics.compute_metrics`, the dataset's preset) to
  ``RESULTS/PROFILE/DATASET/ROW.json``, with the predictions for the curves.
* ``render``: the tables as Markdown and JSON from whatever rows are evaluated
  (``RESULTS/PROFILE/DATASET/table.md|json``), each with the paper's row beside ours, the
  budget, and the paper's ordering checked.
* ``all``: the three in turn.

Exit status: 0 done, 2 bad input (missing dataset, unknown row), 1 a training run failed.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from quadric_slam.errors import InputError
from quadric_slam.scene_io import atomic_write_json

from .table_rows import DATASETS, ROW_KEYS, profile_train_config, row_by_key

DEFAULT_RUNS = Path("runs/tables")
DEFAULT_RESULTS = Path("results/tables")


def run_dir(runs: Path, profile: str, dataset: str, key: str) -> Path:
    return runs / profile / dataset / key


def selected_rows(rows: str | None, dataset: str = "sof") -> list[str]:
    """Row keys in training order: the dataset's rows (``DATASETS[dataset]["rows"]``) when ``rows`` is
    None or "all"; else the comma list ``rows``."""
    if rows in (None, "", "all"):
        return list(DATASETS[dataset]["rows"])
    keys = [k.strip() for k in rows.split(",") if k.strip()]
    for k in keys:
        row_by_key(k)
    return keys


def train_command(cfg_path: Path, data: Path, out: Path, resume: bool, nproc: int) -> list[str]:
    """The ``python -m detector train`` command of one row (``torchrun`` for several processes)."""
    if nproc > 1:
        launcher = [sys.executable, "-m", "torch.distributed.run", f"--nproc_per_node={nproc}", "-m", "detector"]
    else:
        launcher = [sys.executable, "-m", "detector"]
    cmd = launcher + ["train", "--data", str(data), "--config", str(cfg_path), "--out", str(out), "--no-progress"]
    return cmd + (["--resume"] if resume else [])


def _normalised(cfg: dict) -> dict:
    """A training config with every default filled in (the trainer rewrites the file in full)."""
    from detector.config import TrainConfig

    return TrainConfig.from_dict(cfg).to_dict()


def train_runs(jobs: list[tuple[str, Path, dict, Path]], nproc: int = 1) -> int:
    """Train ``(label, run folder, TrainConfig dict, data folder)`` jobs in turn, skipping those with
    weights and resuming those with a checkpoint; 0 when all have weights, 1 on a failed run."""
    for label, out, cfg, data in jobs:
        if (out / "model.safetensors").is_file():
            print(f"[tables] {label}: trained, skipped", flush=True)
            continue
        out.mkdir(parents=True, exist_ok=True)
        cfg_path = out / "train_config.json"
        if cfg_path.is_file() and _normalised(json.loads(cfg_path.read_text())) != _normalised(cfg):
            raise InputError(str(cfg_path), None, None,
                             "this run folder was started with another config; remove the folder to retrain")
        atomic_write_json(cfg_path, cfg)
        resume = (out / "checkpoint.pt").is_file()
        cmd = train_command(cfg_path, data, out, resume, nproc)
        print(f"[tables] {label}: {'resuming' if resume else 'training'} ({cfg['max_iters']} iterations): "
              f"{' '.join(cmd)}", flush=True)
        with open(out / "train.out", "a", encoding="utf-8") as log:
            rc = subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT)
        if rc != 0 or not (out / "model.safetensors").is_file():
            print(f"[tables] {label}: training stopped (exit {rc}); see {out / 'train.out'}", flush=True)
            return 1
    return 0


def train_rows(profile: str, dataset: str, keys: list[str], runs: Path, data: Path, nproc: int) -> int:
    """Train every table row in ``keys`` that has no weights yet (see :func:`train_runs`)."""
    jobs = [(f"{dataset}/{key}", run_dir(runs, profile, dataset, key),
             profile_train_config(profile, dataset, row_by_key(key)), data) for key in keys]
    return train_runs(jobs, nproc)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m eval tables", description=__doc__.split("\n\n")[0])
    ap.add_argument("step", choices=("train", "evaluate", "render", "all"),
                    help="train the rows, evaluate them, render the tables, or all three in order")
    ap.add_argument("--profile", default="cpu", choices=("cpu", "paper"),
                    help="cpu: the budget that fits this machine (default); paper: the paper's schedule (a GPU)")
    ap.add_argument("--dataset", default="sof", choices=tuple(DATASETS), help="sof (fruit scenes) or soe")
    ap.add_argument("--rows", default="all",
                    help=f"comma list of rows (default all: {', '.join(ROW_KEYS)}; on soe the paper's seven)")
    ap.add_argument("--data", default=None, help="dataset folder (default: the dataset's data/ folder)")
    ap.add_argument("--runs", default=str(DEFAULT_RUNS), help="folder of the training runs")
    ap.add_argument("--results", default=str(DEFAULT_RESULTS), help="folder of the evaluated rows and tables")
    ap.add_argument("--nproc", type=int, default=None,
                    help="processes per row under torchrun (default: the CUDA device count, 1 without CUDA)")
    ap.add_argument("--batch-size", type=int, default=8, help="inference batch size of evaluate")
    return ap


def _default_nproc() -> int:
    try:
        import torch

        return max(1, torch.cuda.device_count()) if torch.cuda.is_available() else 1
    except ImportError:
        return 1


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        keys = selected_rows(args.rows, args.dataset)
        data = Path(args.data or DATASETS[args.dataset]["data"])
        for split in ("train", "test"):
            if not (data / split / "annotations.json").is_file():
                raise InputError(str(data / split / "annotations.json"), None, None,
                                 f"no such file (generate the set first: python -m eval generate-"
                                 f"{'fruit' if args.dataset == 'sof' else 'soe'} --out {data})")
        runs, results = Path(args.runs), Path(args.results)
        nproc = args.nproc or _default_nproc()
        if args.step in ("train", "all"):
            rc = train_rows(args.profile, args.dataset, keys, runs, data, nproc)
            if rc:
                return rc
        if args.step in ("evaluate", "all"):
            from .table_eval import evaluate_rows

            evaluate_rows(args.profile, args.dataset, keys, runs, results, data, args.batch_size)
        if args.step in ("render", "all"):
            from .table_render import render_tables

            render_tables(args.profile, args.dataset, results, runs, data)
    except (InputError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
