"""Training loop of Ellipse R-CNN: ``python -m detector train ...`` (see :func:`main`).

Schedule (Sec. V-B): mini-batch SGD with momentum and weight decay, a linear
warmup, then a step learning rate (``lr`` multiplied by ``lr_gamma`` at each
fraction in ``lr_steps`` of the total iterations). On-the-fly augmentation:
flip, shift, rotation (:mod:`detector.augment`).

Determinism and exact resume. The data order of epoch ``e`` is the permutation
``default_rng([seed, e]).permutation(n)``; iteration ``it`` takes batch
``it % iters_per_epoch`` of epoch ``it // iters_per_epoch`` and, with
``WORLD_SIZE`` processes, rank ``r`` its ``r``-th slice (the sharding of a
``DistributedSampler``). Every sample's augmentation is seeded by ``(seed,
epoch, index)``. So the batches are a pure function of the iteration, and a
resumed run skips the consumed batches by starting at the saved iteration. A
checkpoint (``RUN_DIR/checkpoint.pt``, plain tensors and dicts, loadable with
``torch.load(weights_only=True)``) holds the model, optimizer, LR scheduler,
grad scaler, iteration and the python / numpy / torch (and CUDA) RNG states;
on CPU a run interrupted and resumed ends with the same weights as a run
straight through. Checkpoints are written every ``checkpoint_every``
iterations, at ``stop_after``, and on SIGINT / SIGTERM (after the iteration in
flight). A resumed run must use the same config except the budget
(``max_iters`` / ``epochs`` / ``--max-iters``: the schedule is then laid out
over the new total) and the logging cadence (:data:`RESUME_FREE_FIELDS`).
Multi-node resume needs ``RUN_DIR`` on a shared file system.

Outputs (rank 0 only): ``RUN_DIR/log.jsonl`` (one JSON object per line:
``{"type": "train", "iter", "epoch", "lr", "loss", "losses", "sec_per_iter",
"images_per_sec"}`` and ``{"type": "val", "iter", "n_images", "metrics"}`` with
the 2D metrics of :mod:`quadric_slam.detection_metrics`), ``RUN_DIR/train_config.json``,
``RUN_DIR/checkpoint.pt`` and, at the end, ``RUN_DIR/model.safetensors`` +
``RUN_DIR/model.json`` (:mod:`detector.weights_io`).

CUDA: mixed precision (``torch.autocast`` float16 + ``GradScaler``) when
``amp``. Several GPUs / nodes: launch with ``torchrun``; with ``WORLD_SIZE > 1``
the process group is initialised (NCCL on CUDA, Gloo on CPU), the model wrapped
in ``DistributedDataParallel``, ``batch_size`` is per process, and the losses in
the log are rank 0's.
"""
from __future__ import annotations

import argparse
import io
import json
import math
import os
import random
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from quadric_slam.errors import InputError
from quadric_slam.scene_io import atomic_write_bytes, atomic_write_json

from .augment import AugmentParams
from .config import TrainConfig
from .dataset import EllipseDetectionDataset

CHECKPOINT_FORMAT = "ellipse-rcnn-checkpoint"
CHECKPOINT_NAME = "checkpoint.pt"


# ----------------------------------------------------------------------------- schedule


class WarmupStepLR:
    """LR factor of iteration ``it``: linear warmup, then ``gamma ** (number of steps passed)``."""

    def __init__(self, total_iters: int, warmup_iters: int, warmup_factor: float, steps, gamma: float):
        self.total_iters = int(total_iters)
        self.warmup_iters = int(warmup_iters)
        self.warmup_factor = float(warmup_factor)
        self.milestones = [int(round(f * total_iters)) if f <= 1 else int(f) for f in steps]
        self.gamma = float(gamma)

    def __call__(self, it: int) -> float:
        f = self.gamma ** sum(it >= m for m in self.milestones)
        if it < self.warmup_iters:
            alpha = it / max(1, self.warmup_iters)
            f *= self.warmup_factor * (1 - alpha) + alpha
        return f


# ----------------------------------------------------------------------------- data order


def epoch_order(seed: int, epoch: int, n: int, length: int) -> np.ndarray:
    """The sample order of one epoch: a permutation from ``(seed, epoch)``, tiled to ``length``."""
    perm = np.random.default_rng([int(seed), int(epoch)]).permutation(n)
    return np.resize(perm, length) if length > n else perm[:length]


@dataclass(frozen=True)
class BatchPlan:
    n_images: int
    batch_size: int  # per process
    world_size: int
    rank: int
    seed: int

    @property
    def iters_per_epoch(self) -> int:
        return max(1, self.n_images // (self.batch_size * self.world_size))

    def indices(self, it: int) -> tuple[int, np.ndarray]:
        """``(epoch, sample indices of this rank)`` for global iteration ``it``."""
        ipe = self.iters_per_epoch
        epoch, k = divmod(int(it), ipe)
        per_iter = self.batch_size * self.world_size
        order = epoch_order(self.seed, epoch, self.n_images, ipe * per_iter)
        start = k * per_iter + self.rank * self.batch_size
        return epoch, order[start:start + self.batch_size]


class _IterationBatches(torch.utils.data.Dataset):
    """Item ``j`` is the whole batch of iteration ``start + j`` (so a DataLoader's workers stay deterministic)."""

    def __init__(self, dataset: EllipseDetectionDataset, plan: BatchPlan, start: int, stop: int, augment: bool):
        self.dataset, self.plan, self.start, self.stop, self.augment = dataset, plan, start, stop, augment

    def __len__(self) -> int:
        return max(0, self.stop - self.start)

    def __getitem__(self, j: int):
        epoch, idx = self.plan.indices(self.start + j)
        pairs = [self.dataset.sample(int(i), epoch, augment=self.augment) for i in idx]
        return [p[0] for p in pairs], [p[1] for p in pairs]


def _batches(dataset, plan, start, stop, augment, num_workers):
    src = _IterationBatches(dataset, plan, start, stop, augment)
    if num_workers <= 0:
        return (src[j] for j in range(len(src)))
    return iter(torch.utils.data.DataLoader(src, batch_size=None, shuffle=False, num_workers=num_workers,
                                            prefetch_factor=4, persistent_workers=False))


# ----------------------------------------------------------------------------- RNG states and checkpoints


def rng_state() -> dict:
    np_state = np.random.get_state()
    state = {
        "python": random.getstate(),
        "numpy": [np_state[0], np_state[1].tolist(), int(np_state[2]), int(np_state[3]), float(np_state[4])],
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    random.setstate(tuple(x if not isinstance(x, list) else tuple(x) for x in state["python"]))
    n = state["numpy"]
    np.random.set_state((n[0], np.array(n[1], dtype=np.uint32), n[2], n[3], n[4]))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def save_checkpoint(path: Path, **state) -> None:
    buf = io.BytesIO()
    torch.save({"format": CHECKPOINT_FORMAT, "version": 1, **state}, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: Path) -> dict:
    file = str(path)
    if not path.is_file():
        raise InputError(file, None, None, "no checkpoint to resume from")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure is a bad file
        raise InputError(file, None, None, f"not a readable checkpoint ({exc})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise InputError(file, None, "format", "not an Ellipse R-CNN training checkpoint")
    return ckpt


# ----------------------------------------------------------------------------- validation


def validate(model: torch.nn.Module, dataset: EllipseDetectionDataset, config, device, max_images: int,
             batch_size: int = 8) -> dict:
    """The 2D metrics (percent) of ``model`` on the first ``max_images`` images of ``dataset``."""
    from quadric_slam.detection_metrics import ImageDetections, detection_metrics

    from .inference import EllipseDetector

    inner = model.module if hasattr(model, "module") else model
    was_training = inner.training
    cpu_rng = torch.get_rng_state()
    det = EllipseDetector(inner, config, device)
    n = min(len(dataset), max_images) if max_images > 0 else len(dataset)
    images = [dataset.image(i) for i in range(n)]
    preds = det.predict(images, batch_size=batch_size)
    items = [ImageDetections(gt_ellipses=dataset.records[i].ellipses, pred_ellipses=p["ellipses"],
                             pred_scores=p["scores"], width=dataset.records[i].width,
                             height=dataset.records[i].height, key=i)
             for i, p in enumerate(preds)]
    metrics = detection_metrics(items)
    torch.set_rng_state(cpu_rng)
    inner.train(was_training)
    return metrics


# ----------------------------------------------------------------------------- data and initialisation


def build_train_data(cfg: TrainConfig, train_sets: list[Path]):
    """The training data: one set resized to ``image_size`` (the first models), or, with
    ``crop_size > 0``, native-scale crops from the weighted mixture of every set
    (:class:`detector.mixed_data.MixedCropDataset`; box-only annotations allowed)."""
    from .dataset import read_ellipse_coco
    from .mixed_data import CropParams, MixedCropDataset
    from .photometric import PhotometricParams

    if cfg.crop_size <= 0:
        if len(train_sets) != 1:
            raise InputError(str(train_sets[1]), None, None,
                             "several training sets need a native-scale config (crop_size > 0, model.image_size 0)")
        return EllipseDetectionDataset(train_sets[0], cfg.model.image_size, augment_params(cfg), cfg.seed,
                                       cfg.cache_images)
    if cfg.model.image_size != 0:
        raise InputError("(training config)", None, "crop_size",
                         "native-scale crops need model.image_size 0 (the model must not resize its input)")
    if cfg.mix_weights and len(cfg.mix_weights) != len(train_sets):
        raise InputError("(training config)", None, "mix_weights",
                         f"{len(cfg.mix_weights)} weights for {len(train_sets)} training sets")
    sets = [EllipseDetectionDataset(p, 0, None, cfg.seed, cfg.cache_images,
                                    records=read_ellipse_coco(p, require_ellipse=False)) for p in train_sets]
    params = CropParams(crop_size=cfg.crop_size, fruit_px=cfg.model.fruit_px,
                        scale_jitter=tuple(cfg.scale_jitter), flip_prob=cfg.flip_prob if cfg.augment else 0.0,
                        rotation_prob=cfg.rotation_prob if cfg.augment else 0.0,
                        max_rotation_deg=cfg.max_rotation_deg,
                        photometric=PhotometricParams() if cfg.photometric else None)
    return MixedCropDataset(sets, list(cfg.mix_weights) or None, params, cfg.seed, cfg.samples_per_epoch)


#: The parts :func:`init_from_weights` can transfer between architectures: every detector of this
#: project has a ResNet+FPN ``backbone`` and an ``rpn`` (for the Mask R-CNN baselines they sit in
#: ``mask_rcnn``).
TRANSFERABLE_MODULES = ("backbone", "rpn")


def detector_part(model: torch.nn.Module, name: str) -> torch.nn.Module:
    """The ``backbone`` or ``rpn`` module of any detector of :func:`detector.baselines.build_detector`."""
    if name not in TRANSFERABLE_MODULES:
        raise ValueError(f"init_modules: unknown part {name!r} (one of {', '.join(TRANSFERABLE_MODULES)})")
    owner = getattr(model, "mask_rcnn", model)
    return getattr(owner, name)


def init_from_weights(model: torch.nn.Module, path: str | Path, config, modules: Sequence[str] = ()) -> None:
    """Load the tensors of a weights file into ``model`` (fine-tuning or pre-training).

    ``modules`` empty: every tensor, from a model of the same architecture (input-scale and
    inference fields may differ). Else only those parts (:data:`TRANSFERABLE_MODULES`), from a
    model of any architecture whose parts have the same shapes; the rest of ``model`` keeps its
    random initialisation. InputError when the file does not fit."""
    from .weights_io import load_state_into, load_weights

    weights = load_weights(path)
    if not modules:
        if weights.config.architecture != config.architecture:
            raise InputError(str(path), None, "architecture",
                             f"init_weights is a {weights.config.architecture!r} model, the config trains "
                             f"{config.architecture!r} (set init_modules to transfer only the backbone and RPN)")
        load_state_into(model, weights)
        return
    from .baselines import build_detector

    source = build_detector(weights.config)
    load_state_into(source, weights)
    for name in modules:
        try:
            src, dst = detector_part(source, name), detector_part(model, name)
        except ValueError as exc:
            raise InputError("training config", None, "init_modules", str(exc)) from None
        try:
            dst.load_state_dict(src.state_dict(), strict=True)
        except RuntimeError as exc:
            first = str(exc).strip().splitlines()[:2]
            raise InputError(str(path), None, name, "does not fit the model the config describes: "
                             + " ".join(first)) from None


# ----------------------------------------------------------------------------- the loop


@dataclass
class DistInfo:
    world_size: int = 1
    rank: int = 0
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed() -> DistInfo:
    """Initialise the process group when launched by torchrun with ``WORLD_SIZE > 1``."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if torch.cuda.is_available() else "gloo")
    return DistInfo(world, dist.get_rank(), int(os.environ.get("LOCAL_RANK", "0")))


def augment_params(cfg: TrainConfig) -> AugmentParams | None:
    if not cfg.augment:
        return None
    return AugmentParams(flip_prob=cfg.flip_prob, rotation_prob=cfg.rotation_prob,
                         max_rotation_deg=cfg.max_rotation_deg, max_shift_frac=cfg.max_shift_frac)


class _StopFlag:
    """SIGINT / SIGTERM set a flag; the loop checkpoints and stops after the iteration in flight."""

    def __init__(self):
        self.stop = False
        self._old = {}

    def __enter__(self):
        import threading

        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.stop:  # a second signal: stop now
            raise KeyboardInterrupt
        self.stop = True

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)
        return False


#: TrainConfig fields a resumed run may change: the budget (the schedule is laid out over the new
#: total) and logging / checkpoint / validation cadence. Everything else must match the checkpoint.
RESUME_FREE_FIELDS = frozenset({"epochs", "max_iters", "log_every", "checkpoint_every", "val_every_iters",
                                "val_every_epochs", "val_max_images", "num_workers", "cache_images"})


def _resume_relevant(cfg_dict: dict) -> dict:
    """The fields a resume must keep, with defaults filled in (a checkpoint written before a field
    was added carries that field's default)."""
    full = TrainConfig.from_dict(cfg_dict).to_dict()
    return {k: v for k, v in full.items() if k not in RESUME_FREE_FIELDS}


def _append_log(path: Path, obj: dict) -> None:
    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps(obj, allow_nan=False, default=float) + "\n")


def _finite_or_none(d: dict) -> dict:
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


def train(cfg: TrainConfig, train_set: str | Path, out_dir: str | Path, val_set: str | Path | None = None,
          resume: bool = False, max_iters: int | None = None, device: str | None = None,
          stop_after: int | None = None, progress: bool = True) -> dict:
    """Train (or resume) into ``out_dir``; returns a summary dict.

    ``max_iters`` overrides the iteration budget (the schedule is laid out over it);
    ``stop_after`` stops at that iteration with a checkpoint, the schedule unchanged
    (resume later with ``resume=True``). On CPU ``torch.set_num_threads`` gets ``OMP_NUM_THREADS`` when set, else
    every core (shared among a node's processes under torchrun).
    """
    from .baselines import build_detector
    from .weights_io import save_weights

    dist_info = init_distributed()
    out_dir = Path(out_dir)
    if device is None:
        device = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch.device(device)
    if dev.type == "cuda" and dist_info.world_size > 1:
        dev = torch.device("cuda", dist_info.local_rank)
        torch.cuda.set_device(dev)
    if dev.type == "cpu":  # OMP_NUM_THREADS when set, else all cores shared among this node's processes
        omp = os.environ.get("OMP_NUM_THREADS", "")
        threads = int(omp) if omp.isdigit() and int(omp) > 0 else \
            (os.cpu_count() or 1) // int(os.environ.get("LOCAL_WORLD_SIZE", "1"))
        torch.set_num_threads(max(1, threads))
    ckpt_path = out_dir / CHECKPOINT_NAME
    ckpt = load_checkpoint(ckpt_path) if resume else None
    if ckpt is not None:
        saved, now = (_resume_relevant(d) for d in (ckpt["train_config"], cfg.to_dict()))
        if saved != now:
            diff = sorted(k for k in set(saved) | set(now) if saved.get(k) != now.get(k))
            raise InputError(str(ckpt_path), None, "train_config",
                             f"the checkpoint was made with a different training config (fields {diff}); "
                             "resume with the same --config (only the budget and logging may change)")
    if ckpt is None and resume is False and ckpt_path.exists() and dist_info.is_main:
        raise InputError(str(ckpt_path), None, None, "the run folder already holds a checkpoint: pass --resume or use a new --out")

    seed_everything(cfg.seed + dist_info.rank)
    train_sets = [Path(p) for p in (train_set if isinstance(train_set, (list, tuple)) else [train_set])]
    train_data = build_train_data(cfg, train_sets)
    if len(train_data) == 0:
        raise InputError(str(train_sets[0]), None, "images", "the training set has no images")
    val_data = EllipseDetectionDataset(val_set, cfg.model.image_size, None, cfg.seed, cfg.cache_images) if val_set else None
    plan = BatchPlan(len(train_data), cfg.batch_size, dist_info.world_size, dist_info.rank, cfg.seed)
    ipe = plan.iters_per_epoch
    if max_iters:
        total = int(max_iters)
    else:
        total = int(cfg.max_iters) if cfg.max_iters > 0 else int(cfg.epochs) * ipe
    val_every = cfg.val_every_iters if cfg.val_every_iters > 0 else max(1, cfg.val_every_epochs) * ipe

    model = build_detector(cfg.model)
    if cfg.init_weights and ckpt is None:
        init_from_weights(model, cfg.init_weights, cfg.model, cfg.init_modules)
    model = model.to(dev)
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if p.requires_grad:
            (no_decay if p.ndim <= 1 else decay).append(p)  # no weight decay on norms and biases
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    if cfg.optimizer == "sgd":
        optimizer = torch.optim.SGD(groups, lr=cfg.lr, momentum=cfg.momentum)
    elif cfg.optimizer == "adamw":
        optimizer = torch.optim.AdamW(groups, lr=cfg.lr)
    else:
        raise InputError("(training config)", None, "optimizer", f"expected \"sgd\" or \"adamw\", got {cfg.optimizer!r}")
    schedule = WarmupStepLR(total, cfg.warmup_iters, cfg.warmup_factor, cfg.lr_steps, cfg.lr_gamma)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, schedule)
    use_amp = bool(cfg.amp and dev.type == "cuda")
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp)
    start = 0
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        scheduler.lr_lambdas[0] = schedule  # the budget may have been changed by --max-iters
        scaler.load_state_dict(ckpt["scaler"])
        set_rng_state(ckpt["rng"][dist_info.rank] if isinstance(ckpt["rng"], list) else ckpt["rng"])
        start = int(ckpt["iteration"])
        for g, f in zip(optimizer.param_groups, [schedule(start)] * len(optimizer.param_groups)):
            g["lr"] = g["initial_lr"] * f
    train_model = model
    if dist_info.world_size > 1:
        train_model = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[dev.index] if dev.type == "cuda" else None, find_unused_parameters=True)
    model.train()

    log_path = out_dir / "log.jsonl"
    if dist_info.is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_json(out_dir / "train_config.json", cfg.to_dict())
        _append_log(log_path, {"type": "start", "iter": start, "total_iters": total, "iters_per_epoch": ipe,
                               "n_train": len(train_data), "n_val": len(val_data) if val_data else 0,
                               "device": str(dev), "world_size": dist_info.world_size, "amp": use_amp,
                               "threads": torch.get_num_threads(), "time": time.time()})

    def checkpoint(it: int) -> None:
        states = rng_state()
        if dist_info.world_size > 1:
            import torch.distributed as dist

            gathered = [None] * dist_info.world_size
            dist.all_gather_object(gathered, states)
            states = gathered
        if dist_info.is_main:
            save_checkpoint(ckpt_path, iteration=it, total_iters=total, train_config=cfg.to_dict(),
                            world_size=dist_info.world_size, model=model.state_dict(),
                            optimizer=optimizer.state_dict(), scheduler=scheduler.state_dict(),
                            scaler=scaler.state_dict(), rng=states)

    stop_at = total if stop_after is None else min(total, int(stop_after))
    last_val: dict | None = None
    bar = None
    if progress and dist_info.is_main:
        from tqdm import tqdm

        bar = tqdm(total=total, initial=start, desc="train", dynamic_ncols=True, file=sys.stderr)
    it = start
    t_last, it_last = time.perf_counter(), start
    skipped = 0
    interrupted = False
    with _StopFlag() as flag:
        for images, targets in _batches(train_data, plan, start, stop_at, cfg.augment, cfg.num_workers):
            images = [im.to(dev, non_blocking=True) for im in images]
            targets = [{k: v.to(dev, non_blocking=True) for k, v in t.items()} for t in targets]
            with torch.autocast(dev.type, dtype=torch.float16, enabled=use_amp):
                losses = train_model(images, targets)
                loss = sum(losses.values())
            if torch.isfinite(loss):
                scaler.scale(loss).backward()
                if cfg.grad_clip_norm > 0:
                    scaler.unscale_(optimizer)
                    torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip_norm)
                scaler.step(optimizer)
                scaler.update()
            else:
                skipped += 1
            optimizer.zero_grad(set_to_none=True)
            scheduler.step()
            it += 1
            loss_vals = {k: float(v.detach()) for k, v in losses.items()}
            if bar is not None:
                bar.update(1)
                bar.set_postfix({"loss": f"{float(loss.detach()):.3f}",
                                 **{k.replace("loss_", ""): f"{v:.3f}" for k, v in loss_vals.items()}}, refresh=False)
            if dist_info.is_main and (it % cfg.log_every == 0 or it == stop_at):
                now = time.perf_counter()
                spi = (now - t_last) / max(1, it - it_last)
                t_last, it_last = now, it
                _append_log(log_path, _finite_or_none({
                    "type": "train", "iter": it, "epoch": (it - 1) // ipe, "lr": optimizer.param_groups[0]["lr"],
                    "loss": float(loss.detach()), "losses": _finite_or_none(loss_vals), "sec_per_iter": spi,
                    "images_per_sec": cfg.batch_size * dist_info.world_size / spi if spi > 0 else None,
                    "skipped_nonfinite": skipped}))
            if val_data is not None and (it % val_every == 0 or it == total) and dist_info.is_main:
                last_val = validate(model, val_data, cfg.model, dev, cfg.val_max_images)
                _append_log(log_path, {"type": "val", "iter": it, "n_images": min(len(val_data), cfg.val_max_images),
                                       "metrics": last_val})
                if bar is not None:
                    bar.write(f"iter {it}: val AP_star {last_val.get('AP_star')}  AP@0.75 {last_val.get('AP@0.75')}")
            stop_now = flag.stop
            if dist_info.world_size > 1:
                import torch.distributed as dist

                t = torch.tensor([1.0 if stop_now else 0.0], device=dev)
                dist.all_reduce(t)
                stop_now = bool(t.item() > 0)
            if it % cfg.checkpoint_every == 0 or it == stop_at or stop_now:
                checkpoint(it)
            if stop_now:
                interrupted = True
                break
    if bar is not None:
        bar.close()
    finished = it >= total
    summary = {"iterations": it, "total_iters": total, "finished": finished, "interrupted": interrupted,
               "skipped_nonfinite": skipped, "out_dir": str(out_dir), "val": last_val}
    if finished and dist_info.is_main:
        meta = {"train_set": ", ".join(map(str, train_sets)), "val_set": str(val_set) if val_set else None, "iterations": it,
                "train_config": cfg.to_dict(), "val_metrics": last_val, "torch": torch.__version__,
                "created_unix": time.time()}
        weights, cfg_json = save_weights(out_dir / "model.safetensors", model, cfg.model, meta)
        summary["weights"] = str(weights)
        _append_log(log_path, {"type": "done", "iter": it, "weights": str(weights), "time": time.time()})
    if dist_info.world_size > 1:
        import torch.distributed as dist

        dist.barrier()
        dist.destroy_process_group()
    return summary


# ----------------------------------------------------------------------------- command line


def read_train_config(path: str | Path) -> TrainConfig:
    file = str(path)
    p = Path(path)
    if not p.is_file():
        raise InputError(file, None, None, "no such config file")
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(file, None, None, f"not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise InputError(file, None, None, "expected a JSON object (TrainConfig fields)")
    try:
        cfg = TrainConfig.from_dict(data)
    except (TypeError, ValueError) as exc:
        raise InputError(file, None, "model" if "model config" in str(exc) else None, str(exc)) from None
    if cfg.optimizer not in ("sgd", "adamw"):
        raise InputError(file, None, "optimizer", f"expected \"sgd\" or \"adamw\", got {cfg.optimizer!r}")
    for name in ("batch_size", "epochs"):
        if not isinstance(getattr(cfg, name), int) or getattr(cfg, name) <= 0:
            raise InputError(file, None, name, f"expected a positive integer, got {getattr(cfg, name)!r}")
    return cfg


def add_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--data", help="folder with train/annotations.json and test/annotations.json")
    ap.add_argument("--train-set", action="append",
                    help="training annotations.json (instead of --data); repeat for a native-scale mixture "
                         "(weights: the config's mix_weights)")
    ap.add_argument("--val-set", help="validation annotations.json (instead of --data's test/)")
    ap.add_argument("--config", required=True, help="training config JSON (TrainConfig fields)")
    ap.add_argument("--out", required=True, help="run folder: log.jsonl, checkpoint.pt, model.safetensors + model.json")
    ap.add_argument("--resume", action="store_true", help="continue exactly from RUN_DIR/checkpoint.pt")
    ap.add_argument("--max-iters", type=int, default=None, help="iteration budget (overrides the config)")
    ap.add_argument("--stop-after", type=int, default=None,
                    help="stop with a checkpoint at this iteration, schedule unchanged (continue with --resume)")
    ap.add_argument("--device", default=None, help="cpu or cuda (default: cuda when available)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")


def run_from_args(args: argparse.Namespace) -> int:
    cfg = read_train_config(args.config)
    if args.data:
        data = Path(args.data)
        train_set = [Path(p) for p in args.train_set] if args.train_set else data / "train" / "annotations.json"
        val_set = Path(args.val_set) if args.val_set else data / "test" / "annotations.json"
        if not val_set.exists() and not args.val_set:
            val_set = None
    elif args.train_set:
        train_set, val_set = [Path(p) for p in args.train_set], (Path(args.val_set) if args.val_set else None)
    else:
        raise InputError("(command line)", None, "--data", "give --data DIR or --train-set FILE")
    summary = train(cfg, train_set, args.out, val_set, resume=args.resume, max_iters=args.max_iters,
                    device=args.device, stop_after=args.stop_after, progress=not args.no_progress)
    if int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps(summary, default=str))
    return 0
