"""The trainer's pieces, each alone: one step, checkpoint save / restore, the signal flag, the
data order of a resumed run, and the loop's hooks."""
from __future__ import annotations

import os
import signal

import pytest
import torch

from detector.build import build_detector
from detector.config import TrainConfig
from detector.dataset import EllipseDetectionDataset
from detector.train import (BatchPlan, DistInfo, LogHook, StopFlag, TrainHook, Trainer, _batches, build_train_state,
                            load_checkpoint, restore_train_state, train_step, write_checkpoint)
from tests.detector.test_train import TINY
from tests.detector.tiny_coco import write_tiny_coco

CPU = torch.device("cpu")


@pytest.fixture(scope="module")
def train_set(tmp_path_factory):
    return write_tiny_coco(tmp_path_factory.mktemp("steps") / "train", 4, seed=3, objects=(1, 2))


def _setup(cfg: TrainConfig, total: int = 10):
    torch.manual_seed(cfg.seed)
    model = build_detector(cfg.model).train()
    return build_train_state(cfg, model, total, use_amp=False)


def _batch(train_set, cfg: TrainConfig, it: int = 0):
    ds = EllipseDetectionDataset(train_set, cfg.model.image_size, None, cfg.seed)
    plan = BatchPlan(len(ds), cfg.batch_size, 1, 0, cfg.seed)
    return next(_batches(ds, plan, it, it + 1, False, 0))


def test_one_step_changes_the_weights_and_advances_the_schedule(train_set):
    cfg = TrainConfig(model=TINY, batch_size=2, lr=0.01, warmup_iters=4)
    state = _setup(cfg)
    before = {k: v.clone() for k, v in state.model.state_dict().items()}
    lr0 = state.optimizer.param_groups[0]["lr"]
    images, targets = _batch(train_set, cfg)
    loss, losses = train_step(state, state.model, images, targets, CPU)
    assert bool(torch.isfinite(loss)) and set(losses) >= {"loss_ellipse", "loss_classifier", "loss_objectness"}
    assert state.iteration == 1 and state.skipped == 0
    changed = [k for k, v in state.model.state_dict().items()
               if v.is_floating_point() and not torch.equal(v, before[k])]
    assert any("ellipse_head.offsets" in k for k in changed) and any(k.startswith("backbone") for k in changed)
    assert state.optimizer.param_groups[0]["lr"] > lr0  # the warmup ramps up


def test_a_non_finite_loss_skips_the_update(train_set):
    cfg = TrainConfig(model=TINY, batch_size=2)
    state = _setup(cfg)
    before = {k: v.clone() for k, v in state.model.named_parameters()}

    def nan_model(images, targets):
        return {"loss_x": sum(p.sum() for p in state.model.parameters()) * float("nan")}

    train_step(state, nan_model, *_batch(train_set, cfg), CPU)
    assert state.skipped == 1 and state.iteration == 1
    assert all(torch.equal(v, before[k]) for k, v in state.model.named_parameters())


def test_checkpoint_round_trip_restores_every_part(train_set, tmp_path):
    cfg = TrainConfig(model=TINY, batch_size=2)
    state = _setup(cfg, total=20)
    for it in range(2):
        train_step(state, state.model, *_batch(train_set, cfg, it), CPU)
    path = tmp_path / "checkpoint.pt"
    write_checkpoint(path, state, cfg, 20, DistInfo())
    rng_after_save = torch.get_rng_state()
    ckpt = load_checkpoint(path)
    assert ckpt["iteration"] == 2 and ckpt["total_iters"] == 20 and ckpt["train_config"] == cfg.to_dict()
    torch.manual_seed(123)  # restoring must bring the RNG back too
    fresh = _setup(cfg, total=20)
    restore_train_state(fresh, ckpt)
    assert fresh.iteration == 2
    assert torch.equal(torch.get_rng_state(), rng_after_save)
    for k, v in state.model.state_dict().items():
        assert torch.equal(v, fresh.model.state_dict()[k]), k
    assert fresh.scheduler.state_dict()["last_epoch"] == state.scheduler.state_dict()["last_epoch"]
    assert [g["lr"] for g in fresh.optimizer.param_groups] == [g["lr"] for g in state.optimizer.param_groups]
    # the next step of the restored state is the next step of the original
    images, targets = _batch(train_set, cfg, 2)
    torch.manual_seed(5)
    loss_a, _ = train_step(state, state.model, images, targets, CPU)
    torch.manual_seed(5)
    loss_b, _ = train_step(fresh, fresh.model, images, targets, CPU)
    assert torch.equal(loss_a, loss_b)
    for k, v in state.model.state_dict().items():
        assert torch.equal(v, fresh.model.state_dict()[k]), k


def test_resume_takes_the_same_batches_from_the_saved_iteration(train_set):
    cfg = TrainConfig(model=TINY, batch_size=2, augment=True, seed=4)
    from detector.train import augment_params

    ds = EllipseDetectionDataset(train_set, TINY.image_size, augment_params(cfg), cfg.seed)
    plan = BatchPlan(len(ds), cfg.batch_size, 1, 0, cfg.seed)
    straight = list(_batches(ds, plan, 0, 6, True, 0))
    resumed = list(_batches(ds, plan, 3, 6, True, 0))
    for (ia, ta), (ib, tb) in zip(straight[3:], resumed):
        assert all(torch.equal(a, b) for a, b in zip(ia, ib))
        assert all(torch.equal(a["ellipses"], b["ellipses"]) for a, b in zip(ta, tb))


def test_a_signal_sets_the_stop_flag_and_a_second_one_stops_at_once():
    with StopFlag() as flag:
        assert not flag.stop
        os.kill(os.getpid(), signal.SIGTERM)
        assert flag.stop
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
    assert signal.getsignal(signal.SIGTERM) is not flag._handle  # the old handlers are back


class _Recorder(TrainHook):
    def __init__(self):
        self.calls = []

    def before_train(self, trainer):
        self.calls.append(("before", trainer.state.iteration))

    def after_step(self, trainer, loss, losses):
        self.calls.append(("step", trainer.state.iteration))
        if trainer.state.iteration == 2:
            os.kill(os.getpid(), signal.SIGTERM)  # as a user's kill in the middle of the run

    def after_train(self, trainer):
        self.calls.append(("after", trainer.state.iteration))


def test_the_loop_calls_the_hooks_checkpoints_and_stops_on_a_signal(train_set, tmp_path):
    cfg = TrainConfig(model=TINY, batch_size=2, checkpoint_every=100, log_every=1)
    state = _setup(cfg, total=6)
    ds = EllipseDetectionDataset(train_set, TINY.image_size, None, cfg.seed)
    plan = BatchPlan(len(ds), cfg.batch_size, 1, 0, cfg.seed)
    rec = _Recorder()
    log = tmp_path / "log.jsonl"
    trainer = Trainer(state, state.model, cfg, CPU, False, 6, 6, tmp_path / "checkpoint.pt", DistInfo(),
                      [rec, LogHook(log, cfg.log_every, cfg.batch_size, plan.iters_per_epoch)])
    trainer.run(_batches(ds, plan, 0, 6, False, 0))
    assert rec.calls == [("before", 0), ("step", 1), ("step", 2), ("after", 2)]
    assert trainer.interrupted and load_checkpoint(tmp_path / "checkpoint.pt")["iteration"] == 2
    import json

    lines = [json.loads(x) for x in log.read_text().splitlines()]
    assert [x["iter"] for x in lines] == [1, 2] and all(x["type"] == "train" for x in lines)
    assert set(lines[0]) == {"type", "iter", "epoch", "lr", "loss", "losses", "sec_per_iter", "images_per_sec",
                             "skipped_nonfinite"}
