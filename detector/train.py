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
    """The ``backbone`` or ``rpn`` module of any detector of :func:`detector.build.build_detector`."""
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
    from .build import build_detector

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


class StopFlag:
    """SIGINT / SIGTERM set a flag (in the main thread); the loop checkpoints and stops after the
    iteration in flight. A second signal stops at once (``KeyboardInterrupt``)."""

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


def setup_device(device: str | None, dist_info: DistInfo) -> torch.device:
    """The training device: ``device``, else CUDA when available (this process's GPU under torchrun),
    else the CPU with ``OMP_NUM_THREADS`` threads when set, else every core shared among a node's processes."""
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
    return dev


def checkpoint_to_resume(cfg: TrainConfig, ckpt_path: Path, resume: bool, dist_info: DistInfo) -> dict | None:
    """The checkpoint a resumed run continues from (None for a fresh run). InputError when it was made
    with another training config (but for :data:`RESUME_FREE_FIELDS`), or when a fresh run would
    overwrite a run folder's checkpoint."""
    ckpt = load_checkpoint(ckpt_path) if resume else None
    if ckpt is not None:
        saved, now = (_resume_relevant(d) for d in (ckpt["train_config"], cfg.to_dict()))
        if saved != now:
            diff = sorted(k for k in set(saved) | set(now) if saved.get(k) != now.get(k))
            raise InputError(str(ckpt_path), None, "train_config",
                             f"the checkpoint was made with a different training config (fields {diff}); "
                             "resume with the same --config (only the budget and logging may change)")
    if ckpt is None and resume is False and ckpt_path.exists() and dist_info.is_main:
        raise InputError(str(ckpt_path), None, None,
                         "the run folder already holds a checkpoint: pass --resume or use a new --out")
    return ckpt


def total_iterations(cfg: TrainConfig, iters_per_epoch: int, max_iters: int | None = None) -> int:
    """The iteration budget: ``max_iters`` (the command line), else ``cfg.max_iters``, else ``epochs`` epochs."""
    if max_iters:
        return int(max_iters)
    return int(cfg.max_iters) if cfg.max_iters > 0 else int(cfg.epochs) * iters_per_epoch


def build_optimizer(cfg: TrainConfig, model: torch.nn.Module) -> torch.optim.Optimizer:
    """SGD with momentum (the paper) or AdamW over the trainable parameters, weight decay only on
    weights of two or more dimensions (none on norms and biases)."""
    decay, no_decay = [], []
    for _, p in model.named_parameters():
        if p.requires_grad:
            (no_decay if p.ndim <= 1 else decay).append(p)
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    if cfg.optimizer == "sgd":
        return torch.optim.SGD(groups, lr=cfg.lr, momentum=cfg.momentum)
    if cfg.optimizer == "adamw":
        return torch.optim.AdamW(groups, lr=cfg.lr)
    raise InputError("(training config)", None, "optimizer", f"expected \"sgd\" or \"adamw\", got {cfg.optimizer!r}")


@dataclass
class TrainState:
    """What one training step changes and a checkpoint holds: the model (unwrapped), optimizer,
    LR schedule (``schedule`` is the factor of iteration ``it``, ``scheduler`` applies it), grad
    scaler, the number of iterations done and of steps skipped for a non-finite loss."""

    model: torch.nn.Module
    optimizer: torch.optim.Optimizer
    schedule: WarmupStepLR
    scheduler: torch.optim.lr_scheduler.LambdaLR
    scaler: torch.amp.GradScaler
    iteration: int = 0
    skipped: int = 0


def build_train_state(cfg: TrainConfig, model: torch.nn.Module, total: int, use_amp: bool) -> TrainState:
    """Optimizer, schedule over ``total`` iterations and grad scaler (enabled with ``use_amp``) for ``model``."""
    optimizer = build_optimizer(cfg, model)
    schedule = WarmupStepLR(total, cfg.warmup_iters, cfg.warmup_factor, cfg.lr_steps, cfg.lr_gamma)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, schedule)
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp)
    return TrainState(model, optimizer, schedule, scheduler, scaler)


def restore_train_state(state: TrainState, ckpt: dict, rank: int = 0) -> None:
    """Resume ``state`` from a checkpoint: tensors, optimizer, scheduler, scaler, this rank's RNG
    states and the iteration; the LR is that of ``state.schedule`` (the budget may have changed)."""
    state.model.load_state_dict(ckpt["model"])
    state.optimizer.load_state_dict(ckpt["optimizer"])
    state.scheduler.load_state_dict(ckpt["scheduler"])
    state.scheduler.lr_lambdas[0] = state.schedule  # the budget may have been changed by --max-iters
    state.scaler.load_state_dict(ckpt["scaler"])
    set_rng_state(ckpt["rng"][rank] if isinstance(ckpt["rng"], list) else ckpt["rng"])
    state.iteration = int(ckpt["iteration"])
    for g in state.optimizer.param_groups:
        g["lr"] = g["initial_lr"] * state.schedule(state.iteration)


def write_checkpoint(path: Path, state: TrainState, cfg: TrainConfig, total: int, dist_info: DistInfo) -> None:
    """``RUN_DIR/checkpoint.pt`` of ``state`` (rank 0 writes; every rank's RNG states are gathered)."""
    states = rng_state()
    if dist_info.world_size > 1:
        import torch.distributed as dist

        gathered = [None] * dist_info.world_size
        dist.all_gather_object(gathered, states)
        states = gathered
    if dist_info.is_main:
        save_checkpoint(path, iteration=state.iteration, total_iters=total, train_config=cfg.to_dict(),
                        world_size=dist_info.world_size, model=state.model.state_dict(),
                        optimizer=state.optimizer.state_dict(), scheduler=state.scheduler.state_dict(),
                        scaler=state.scaler.state_dict(), rng=states)


def train_step(state: TrainState, train_model: torch.nn.Module, images: list[torch.Tensor], targets: list[dict],
               device: torch.device, use_amp: bool = False, grad_clip_norm: float = 0.0) -> tuple[torch.Tensor, dict]:
    """One iteration: forward (autocast float16 with ``use_amp``), backward and optimizer step when the
    total loss is finite (else the step is skipped and counted), gradient-norm clipping when
    ``grad_clip_norm > 0``, then the LR schedule steps. ``train_model`` is ``state.model`` or its DDP
    wrapper. Returns the total loss and each loss as a float."""
    images = [im.to(device, non_blocking=True) for im in images]
    targets = [{k: v.to(device, non_blocking=True) for k, v in t.items()} for t in targets]
    with torch.autocast(device.type, dtype=torch.float16, enabled=use_amp):
        losses = train_model(images, targets)
        loss = sum(losses.values())
    if torch.isfinite(loss):
        state.scaler.scale(loss).backward()
        if grad_clip_norm > 0:
            state.scaler.unscale_(state.optimizer)
            torch.nn.utils.clip_grad_norm_(state.model.parameters(), grad_clip_norm)
        state.scaler.step(state.optimizer)
        state.scaler.update()
    else:
        state.skipped += 1
    state.optimizer.zero_grad(set_to_none=True)
    state.scheduler.step()
    state.iteration += 1
    return loss, {k: float(v.detach()) for k, v in losses.items()}


# ----------------------------------------------------------------------------- the loop and its hooks


class TrainHook:
    """A hook of :class:`Trainer` (Detectron2's ``HookBase``): called before the first step, after
    every step (in the order the hooks are given) and after the loop."""

    def before_train(self, trainer: "Trainer") -> None:
        pass

    def after_step(self, trainer: "Trainer", loss: torch.Tensor, losses: dict[str, float]) -> None:
        pass

    def after_train(self, trainer: "Trainer") -> None:
        pass


class ProgressHook(TrainHook):
    """A tqdm bar on stderr (rank 0) with the losses; validation lines are written through it."""

    def before_train(self, trainer: "Trainer") -> None:
        from tqdm import tqdm

        trainer.bar = tqdm(total=trainer.total, initial=trainer.state.iteration, desc="train", dynamic_ncols=True,
                           file=sys.stderr)

    def after_step(self, trainer: "Trainer", loss: torch.Tensor, losses: dict[str, float]) -> None:
        trainer.bar.update(1)
        trainer.bar.set_postfix({"loss": f"{float(loss.detach()):.3f}",
                                 **{k.replace("loss_", ""): f"{v:.3f}" for k, v in losses.items()}}, refresh=False)

    def after_train(self, trainer: "Trainer") -> None:
        trainer.bar.close()


class LogHook(TrainHook):
    """A ``{"type": "train", ...}`` line of ``log.jsonl`` every ``log_every`` iterations and at the
    stop: LR, total and per-term losses (non-finite as null), seconds per iteration since the last
    line, images per second (all processes), steps skipped so far."""

    def __init__(self, log_path: Path, log_every: int, images_per_iter: int, iters_per_epoch: int):
        self.log_path, self.log_every = log_path, int(log_every)
        self.images_per_iter, self.iters_per_epoch = int(images_per_iter), int(iters_per_epoch)

    def before_train(self, trainer: "Trainer") -> None:
        self.t_last, self.it_last = time.perf_counter(), trainer.state.iteration

    def after_step(self, trainer: "Trainer", loss: torch.Tensor, losses: dict[str, float]) -> None:
        it = trainer.state.iteration
        if not (it % self.log_every == 0 or it == trainer.stop_at):
            return
        now = time.perf_counter()
        spi = (now - self.t_last) / max(1, it - self.it_last)
        self.t_last, self.it_last = now, it
        _append_log(self.log_path, _finite_or_none({
            "type": "train", "iter": it, "epoch": (it - 1) // self.iters_per_epoch,
            "lr": trainer.state.optimizer.param_groups[0]["lr"], "loss": float(loss.detach()),
            "losses": _finite_or_none(losses), "sec_per_iter": spi,
            "images_per_sec": self.images_per_iter / spi if spi > 0 else None,
            "skipped_nonfinite": trainer.state.skipped}))


class ValidationHook(TrainHook):
    """The 2D metrics of the model on the validation set (:func:`validate`) every ``every`` iterations
    and at the end of the budget, as a ``{"type": "val", ...}`` line of ``log.jsonl``; the last are
    ``trainer.last_val``."""

    def __init__(self, log_path: Path, val_data: EllipseDetectionDataset, model_config, device: torch.device,
                 every: int, max_images: int):
        self.log_path, self.val_data, self.model_config, self.device = log_path, val_data, model_config, device
        self.every, self.max_images = int(every), int(max_images)

    def after_step(self, trainer: "Trainer", loss: torch.Tensor, losses: dict[str, float]) -> None:
        it = trainer.state.iteration
        if not (it % self.every == 0 or it == trainer.total):
            return
        trainer.last_val = validate(trainer.state.model, self.val_data, self.model_config, self.device, self.max_images)
        _append_log(self.log_path, {"type": "val", "iter": it, "n_images": min(len(self.val_data), self.max_images),
                                    "metrics": trainer.last_val})
        if trainer.bar is not None:
            trainer.bar.write(f"iter {it}: val AP_star {trainer.last_val.get('AP_star')}  "
                              f"AP@0.75 {trainer.last_val.get('AP@0.75')}")


def stop_requested(flag: bool, dist_info: DistInfo, device: torch.device) -> bool:
    """Whether to stop now: this process's signal flag, or, with several processes, any process's."""
    if dist_info.world_size <= 1:
        return flag
    import torch.distributed as dist

    t = torch.tensor([1.0 if flag else 0.0], device=device)
    dist.all_reduce(t)
    return bool(t.item() > 0)


class Trainer:
    """The loop (Detectron2's ``TrainerBase``): for each batch one :func:`train_step`, the hooks'
    ``after_step``, then a checkpoint every ``checkpoint_every`` iterations, at ``stop_at`` and on a
    signal (SIGINT / SIGTERM, :class:`StopFlag`), after which the loop stops."""

    def __init__(self, state: TrainState, train_model: torch.nn.Module, cfg: TrainConfig, device: torch.device,
                 use_amp: bool, total: int, stop_at: int, checkpoint_path: Path, dist_info: DistInfo,
                 hooks: Sequence[TrainHook] = ()):
        self.state, self.train_model, self.cfg, self.device, self.use_amp = state, train_model, cfg, device, use_amp
        self.total, self.stop_at, self.checkpoint_path, self.dist_info = total, stop_at, checkpoint_path, dist_info
        self.hooks = list(hooks)
        self.bar = None  # the progress bar, when a ProgressHook made one
        self.last_val: dict | None = None
        self.interrupted = False

    def checkpoint(self) -> None:
        write_checkpoint(self.checkpoint_path, self.state, self.cfg, self.total, self.dist_info)

    def run(self, batches) -> None:
        """Train on ``batches`` (``(images, targets)`` of iterations ``state.iteration .. stop_at - 1``)."""
        for h in self.hooks:
            h.before_train(self)
        with StopFlag() as flag:
            for images, targets in batches:
                loss, losses = train_step(self.state, self.train_model, images, targets, self.device, self.use_amp,
                                          self.cfg.grad_clip_norm)
                for h in self.hooks:
                    h.after_step(self, loss, losses)
                stop_now = stop_requested(flag.stop, self.dist_info, self.device)
                it = self.state.iteration
                if it % self.cfg.checkpoint_every == 0 or it == self.stop_at or stop_now:
                    self.checkpoint()
                if stop_now:
                    self.interrupted = True
                    break
        for h in self.hooks:
            h.after_train(self)


def train(cfg: TrainConfig, train_set: str | Path, out_dir: str | Path, val_set: str | Path | None = None,
          resume: bool = False, max_iters: int | None = None, device: str | None = None,
          stop_after: int | None = None, progress: bool = True) -> dict:
    """Train (or resume) into ``out_dir``; returns a summary dict.

    ``max_iters`` overrides the iteration budget (the schedule is laid out over it);
    ``stop_after`` stops at that iteration with a checkpoint, the schedule unchanged
    (resume later with ``resume=True``). On CPU ``torch.set_num_threads`` gets ``OMP_NUM_THREADS`` when set, else
    every core (shared among a node's processes under torchrun).
    """
    from .build import build_detector
    from .weights_io import save_weights

    dist_info = init_distributed()
    out_dir = Path(out_dir)
    dev = setup_device(device, dist_info)
    ckpt_path = out_dir / CHECKPOINT_NAME
    ckpt = checkpoint_to_resume(cfg, ckpt_path, resume, dist_info)

    seed_everything(cfg.seed + dist_info.rank)
    train_sets = [Path(p) for p in (train_set if isinstance(train_set, (list, tuple)) else [train_set])]
    train_data = build_train_data(cfg, train_sets)
    if len(train_data) == 0:
        raise InputError(str(train_sets[0]), None, "images", "the training set has no images")
    val_data = (EllipseDetectionDataset(val_set, cfg.model.image_size, None, cfg.seed, cfg.cache_images)
                if val_set else None)
    plan = BatchPlan(len(train_data), cfg.batch_size, dist_info.world_size, dist_info.rank, cfg.seed)
    ipe = plan.iters_per_epoch
    total = total_iterations(cfg, ipe, max_iters)
    val_every = cfg.val_every_iters if cfg.val_every_iters > 0 else max(1, cfg.val_every_epochs) * ipe

    model = build_detector(cfg.model)
    if cfg.init_weights and ckpt is None:
        init_from_weights(model, cfg.init_weights, cfg.model, cfg.init_modules)
    heads = getattr(model, "roi_heads", None)
    # the second-stage heads are fitted on the frozen detector (detector.rescoring,
    # detector.ellipse_refinement): carried as they are
    for attr, name, option in (("rescorer", "the re-scorer (model.rescoring_head)", ""),
                               ("refiner", "the ellipse refiner (model.ellipse_refiner_head)", " --head refiner")):
        head = getattr(heads, attr, None)
        if head is not None:
            head.requires_grad_(False)
            if dist_info.is_main:
                print(f"note: {name} is not trained here; refit it on the trained model with "
                      f"scripts/fit_rescorer.py{option}", file=sys.stderr)
    model = model.to(dev)
    use_amp = bool(cfg.amp and dev.type == "cuda")
    state = build_train_state(cfg, model, total, use_amp)
    if ckpt is not None:
        restore_train_state(state, ckpt, dist_info.rank)
    start = state.iteration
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
    stop_at = total if stop_after is None else min(total, int(stop_after))
    hooks: list[TrainHook] = []
    if dist_info.is_main:
        if progress:
            hooks.append(ProgressHook())
        hooks.append(LogHook(log_path, cfg.log_every, cfg.batch_size * dist_info.world_size, ipe))
        if val_data is not None:
            hooks.append(ValidationHook(log_path, val_data, cfg.model, dev, val_every, cfg.val_max_images))
    trainer = Trainer(state, train_model, cfg, dev, use_amp, total, stop_at, ckpt_path, dist_info, hooks)
    trainer.run(_batches(train_data, plan, start, stop_at, cfg.augment, cfg.num_workers))

    it = state.iteration
    finished = it >= total
    summary = {"iterations": it, "total_iters": total, "finished": finished, "interrupted": trainer.interrupted,
               "skipped_nonfinite": state.skipped, "out_dir": str(out_dir), "val": trainer.last_val}
    if finished and dist_info.is_main:
        meta = {"train_set": ", ".join(map(str, train_sets)), "val_set": str(val_set) if val_set else None,
                "iterations": it, "train_config": cfg.to_dict(), "val_metrics": trainer.last_val,
                "torch": torch.__version__, "created_unix": time.time()}
        weights, _ = save_weights(out_dir / "model.safetensors", model, cfg.model, meta)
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
    ap.add_argument("--data", help="folder with train/annotations.json (and val/annotations.json, the validation "
                                   "split watched during training; the test split is never used)")
    ap.add_argument("--train-set", action="append",
                    help="training annotations.json (instead of --data); repeat for a native-scale mixture "
                         "(weights: the config's mix_weights)")
    ap.add_argument("--val-set", help="validation annotations.json (instead of --data's val/)")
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
        val_set = Path(args.val_set) if args.val_set else data / "val" / "annotations.json"
        if not val_set.exists() and not args.val_set:
            val_set = None  # no validation split: train without validating (never on DIR/test)
    elif args.train_set:
        train_set, val_set = [Path(p) for p in args.train_set], (Path(args.val_set) if args.val_set else None)
    else:
        raise InputError("(command line)", None, "--data", "give --data DIR or --train-set FILE")
    summary = train(cfg, train_set, args.out, val_set, resume=args.resume, max_iters=args.max_iters,
                    device=args.device, stop_after=args.stop_after, progress=not args.no_progress)
    if int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps(summary, default=str))
    return 0
