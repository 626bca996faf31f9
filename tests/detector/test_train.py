"""The training command: a short run drives the loss down and the predictions onto the ground truth;
checkpoints resume exactly; the schedule and the data order are deterministic."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from detector.__main__ import main as detector_main
from detector.config import ModelConfig, TrainConfig
from detector.inference import EllipseDetector
from detector.train import BatchPlan, WarmupStepLR, load_checkpoint, train
from detector.dataset import read_ellipse_coco
from detector.image_io import read_image_rgb
from detector.weights_io import load_weights
from quadric_slam.errors import InputError
from quadric_slam.iou import ellipse_iou_matrix
from tests.detector.tiny_coco import write_tiny_coco

# a small model on 64-pixel inputs (the 128-pixel images are resized by the dataset) so training is fast
TINY = ModelConfig(image_size=64, fpn_channels=32, representation_size=128, box_batch_size_per_image=32,
                   rpn_batch_size_per_image=64, rpn_pre_nms_top_n_train=100, rpn_post_nms_top_n_train=50,
                   rpn_pre_nms_top_n_test=50, rpn_post_nms_top_n_test=30)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    write_tiny_coco(root / "train", 2, seed=7, objects=(2, 2))
    write_tiny_coco(root / "test", 1, seed=7, objects=(2, 2))  # the first training scene: validation measures the fit
    return root


def _config_file(tmp_path, **kw) -> str:
    cfg = TrainConfig(model=TINY, **kw)
    p = tmp_path / "cfg.json"
    p.write_text(json.dumps(cfg.to_dict()))
    return str(p)


def test_short_training_fits_the_image_and_ships_weights(data, tmp_path):
    """60 iterations on one image (through the command, interrupted at 30 and resumed) fit its two ellipses."""
    out = tmp_path / "run"
    test_set = str(data / "test" / "annotations.json")
    cfg = _config_file(tmp_path, batch_size=1, optimizer="adamw", lr=3e-3, warmup_iters=10, max_iters=60,
                       augment=False, log_every=1, val_every_iters=60, checkpoint_every=1000, grad_clip_norm=10.0)
    args = ["train", "--train-set", test_set, "--val-set", test_set, "--config", cfg, "--out", str(out),
            "--device", "cpu", "--no-progress"]
    assert detector_main(args + ["--stop-after", "30"]) == 0
    assert (out / "checkpoint.pt").is_file() and not (out / "model.safetensors").exists()
    assert detector_main(args + ["--resume"]) == 0
    log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    steps = [d for d in log if d["type"] == "train"]
    assert [d["iter"] for d in steps] == list(range(1, 61))
    for key in ("loss_objectness", "loss_classifier", "loss_ellipse"):
        assert steps[-1]["losses"][key] < 0.5 * steps[0]["losses"][key], key
    val = [d for d in log if d["type"] == "val"]
    assert len(val) == 1 and val[0]["iter"] == 60 and val[0]["metrics"]["AP_star"] is not None
    weights = load_weights(out / "model.safetensors")
    assert weights.config == TINY and weights.metadata["iterations"] == 60
    det = EllipseDetector.load(out / "model.safetensors", "cpu")
    rec = read_ellipse_coco(test_set)[0]
    pred = det.predict([read_image_rgb(rec.path)])[0]  # 128-px image, 64-px model: mapped back to 128 px
    keep = pred["scores"] > 0.5
    iou = ellipse_iou_matrix(rec.ellipses, pred["ellipses"][keep])
    assert iou.shape[1] > 0 and (iou.max(axis=1) > 0.7).all(), iou
    # evaluate writes COCO results with ellipses for `python -m eval metrics`
    pred_path = tmp_path / "pred.json"
    assert detector_main(["evaluate", "--weights", str(out / "model.safetensors"), "--set", test_set,
                          "--out", str(pred_path), "--device", "cpu"]) == 0
    results = json.loads(pred_path.read_text())
    assert results and {"image_id", "category_id", "bbox", "score", "ellipse", "sigma"} <= set(results[0])
    assert len(results) == len(pred["scores"])


def test_interrupted_run_resumes_exactly(data, tmp_path):
    kw = dict(batch_size=2, lr=0.01, warmup_iters=2, max_iters=4, augment=True, log_every=1, checkpoint_every=100,
              lr_steps=(0.5,))
    cfg = TrainConfig(model=TINY, **kw)
    train_set = data / "train" / "annotations.json"
    straight = train(cfg, train_set, tmp_path / "a", progress=False)
    first = train(cfg, train_set, tmp_path / "b", stop_after=2, progress=False)
    assert first["iterations"] == 2 and not first["finished"] and not (tmp_path / "b" / "model.safetensors").exists()
    ckpt = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)  # plain tensors and dicts
    assert ckpt["iteration"] == 2 and set(ckpt["rng"]) >= {"python", "numpy", "torch"}
    with pytest.raises(InputError, match="already holds a checkpoint"):
        train(cfg, train_set, tmp_path / "b", progress=False)
    resumed = train(cfg, train_set, tmp_path / "b", resume=True, progress=False)
    assert straight["finished"] and resumed["finished"] and resumed["iterations"] == 4
    a = load_weights(tmp_path / "a" / "model.safetensors").state_dict
    b = load_weights(tmp_path / "b" / "model.safetensors").state_dict
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    ca, cb = load_checkpoint(tmp_path / "a" / "checkpoint.pt"), load_checkpoint(tmp_path / "b" / "checkpoint.pt")
    for sa, sb in zip(ca["optimizer"]["state"].values(), cb["optimizer"]["state"].values()):
        assert torch.equal(sa["momentum_buffer"], sb["momentum_buffer"])
    assert ca["scheduler"]["last_epoch"] == cb["scheduler"]["last_epoch"] == 4
    other = TrainConfig(model=TINY, **{**kw, "lr": 0.02})
    with pytest.raises(InputError, match="different training config"):
        train(other, train_set, tmp_path / "b", resume=True, progress=False)


def test_schedule_warmup_and_steps():
    s = WarmupStepLR(total_iters=1000, warmup_iters=100, warmup_factor=0.001, steps=(0.7, 0.9), gamma=0.1)
    assert s(0) == pytest.approx(0.001)
    assert s(50) == pytest.approx(0.5 * 0.001 + 0.5)
    assert s(100) == s(699) == 1.0
    assert s(700) == pytest.approx(0.1) and s(900) == pytest.approx(0.01)


def test_batch_plan_is_a_deterministic_sharded_permutation():
    one = BatchPlan(n_images=20, batch_size=4, world_size=1, rank=0, seed=3)
    assert one.iters_per_epoch == 5
    epoch0 = np.concatenate([one.indices(it)[1] for it in range(5)])
    assert sorted(epoch0) == list(range(20))
    assert one.indices(5)[0] == 1 and not np.array_equal(one.indices(5)[1], one.indices(0)[1])
    # two ranks split each iteration's 2 x 2 samples without overlap
    r0, r1 = (BatchPlan(20, 2, 2, r, 3) for r in (0, 1))
    for it in range(5):
        both = np.concatenate([r0.indices(it)[1], r1.indices(it)[1]])
        np.testing.assert_array_equal(both, one.indices(it)[1])
    tiny = BatchPlan(n_images=3, batch_size=8, world_size=1, rank=0, seed=0)
    assert tiny.iters_per_epoch == 1 and len(tiny.indices(0)[1]) == 8


def test_bad_config_and_data_exit_2(data, tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"batch_size": 2, "no_such_option": 1}))
    assert detector_main(["train", "--data", str(data), "--config", str(bad), "--out", str(tmp_path / "r")]) == 2
    assert "no_such_option" in capsys.readouterr().err
    good = _config_file(tmp_path, max_iters=1)
    assert detector_main(["train", "--data", str(tmp_path / "nothing"), "--config", good,
                          "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "no such annotations file" in err and "Traceback" not in err


def test_loader_workers_give_the_same_batches(data):
    from detector.augment import AugmentParams
    from detector.dataset import EllipseDetectionDataset
    from detector.train import _batches

    ds = EllipseDetectionDataset(data / "train" / "annotations.json", 64, AugmentParams(rotation_prob=1.0), seed=4)
    plan = BatchPlan(len(ds), 2, 1, 0, 4)
    inline = list(_batches(ds, plan, 1, 4, True, 0))
    workers = list(_batches(ds, plan, 1, 4, True, 1))
    assert len(inline) == len(workers) == 3
    for (ia, ta), (ib, tb) in zip(inline, workers):
        assert all(torch.equal(a, b) for a, b in zip(ia, ib))
        assert all(torch.equal(a["ellipses"], b["ellipses"]) for a, b in zip(ta, tb))


@pytest.mark.parametrize("name", ["fruit_cpu.json", "soe_cpu.json", "fruit_gpu.json"])
def test_shipped_training_configs_parse(name):
    from pathlib import Path

    from detector.train import read_train_config

    cfg = read_train_config(Path(__file__).resolve().parents[2] / "detector" / "configs" / name)
    assert cfg.batch_size == 8 and cfg.max_iters > 0 and cfg.optimizer in ("sgd", "adamw")


def test_data_folder_validates_on_its_val_split_never_on_test(data, tmp_path, monkeypatch):
    """``--data DIR`` watches DIR/val during training; with no val/ it trains unvalidated, never on DIR/test."""
    import shutil

    import detector.train as train_module

    data = shutil.copytree(data, tmp_path / "data")  # the module's folder stays as it is
    seen = []
    monkeypatch.setattr(train_module, "train", lambda cfg, train_set, out, val_set, **kw: seen.append(val_set) or {})
    cfg = _config_file(tmp_path, max_iters=1)
    assert detector_main(["train", "--data", str(data), "--config", cfg, "--out", str(tmp_path / "a")]) == 0
    assert seen[-1] is None  # data has train/ and test/ only
    write_tiny_coco(data / "val", 1, seed=8, objects=(1, 1))
    assert detector_main(["train", "--data", str(data), "--config", cfg, "--out", str(tmp_path / "b")]) == 0
    assert seen[-1] == data / "val" / "annotations.json"


def test_training_leaves_the_second_stage_heads_as_they_are(data, tmp_path, capsys):
    """The re-scorer and the ellipse refiner are fitted on the frozen detector, never by `train`."""
    from dataclasses import replace

    model = replace(TINY, rescoring_head=True, ellipse_refiner_head=True)
    cfg = TrainConfig(model=model, batch_size=1, lr=0.01, warmup_iters=1, max_iters=2, augment=False,
                      log_every=1, val_every_iters=1000, checkpoint_every=1000)
    p = tmp_path / "cfg.json"
    p.write_text(json.dumps(cfg.to_dict()))
    out = tmp_path / "run"
    test_set = str(data / "test" / "annotations.json")
    assert detector_main(["train", "--train-set", test_set, "--config", str(p), "--out", str(out),
                          "--device", "cpu", "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert "the re-scorer (model.rescoring_head) is not trained here" in err
    assert "fit_rescorer.py --head refiner" in err
    state = load_weights(out / "model.safetensors").state_dict
    for name in ("roi_heads.rescorer.delta.weight", "roi_heads.refiner.corrections.weight"):
        assert torch.count_nonzero(state[name]) == 0, name  # still the zero start
    assert torch.count_nonzero(state["roi_heads.ellipse_head.offsets.weight"]) > 0
