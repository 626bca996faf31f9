"""Inference rewrites (BatchNorm folding, channels_last) keep every output of every architecture."""
from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from torch import nn

from detector.baselines import build_detector
from detector.config import ModelConfig
from detector.inference import EllipseDetector
from detector.inference_speed import fold_resnet_batch_norms, prepare_for_inference
from detector.weights_io import save_weights


def _trained_like(config: ModelConfig) -> nn.Module:
    """A random model whose BatchNorms have non-trivial statistics (as after training)."""
    torch.manual_seed(0)
    model = build_detector(config)
    for m in model.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.2, 0.2)
    return model.eval()


@pytest.mark.parametrize("arch", ["ellipse_rcnn", "mask_rcnn_plus"])
def test_prepared_model_gives_the_same_detections(arch):
    config = ModelConfig(architecture=arch, image_size=0, fpn_channels=16, representation_size=32,
                         score_thresh=0.0, rpn_post_nms_top_n_test=30)
    plain = _trained_like(config)
    fast = prepare_for_inference(copy.deepcopy(plain))
    body = getattr(fast, "mask_rcnn", fast).backbone.body
    assert not any(isinstance(m, nn.BatchNorm2d) for m in body.modules())
    x = [torch.rand(3, 96, 130, generator=torch.Generator().manual_seed(1))]
    with torch.inference_mode():
        a, b = plain(x)[0], fast(x)[0]
    assert len(a["scores"]) > 0 and len(a["scores"]) == len(b["scores"])
    torch.testing.assert_close(b["scores"], a["scores"], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(b["ellipses"], a["ellipses"], atol=1e-3, rtol=1e-4)


def test_folding_needs_eval_mode_and_counts_what_it_folds():
    model = _trained_like(ModelConfig(fpn_channels=16, representation_size=32))
    body = model.backbone.body
    n_bn = sum(isinstance(m, nn.BatchNorm2d) for m in body.modules())
    body.train()
    with pytest.raises(ValueError, match="eval mode"):
        fold_resnet_batch_norms(body)
    body.eval()
    assert fold_resnet_batch_norms(body) == n_bn > 0


def test_loaded_detector_runs_the_prepared_copy_and_keeps_its_model(tmp_path):
    config = ModelConfig(image_size=0, fpn_channels=16, representation_size=32, score_thresh=0.0)
    model = _trained_like(config)
    path = tmp_path / "w.safetensors"
    save_weights(path, model, config)
    det = EllipseDetector.load(path, "cpu")
    assert any(isinstance(m, nn.BatchNorm2d) for m in det.model.modules())  # det.model is the file's model
    plain = EllipseDetector(model, config, torch.device("cpu"))
    img = (np.random.default_rng(0).random((90, 120, 3)) * 255).astype(np.uint8)
    a, b = plain.predict([img], scale=1.0)[0], det.predict([img], scale=1.0)[0]
    assert len(a["scores"]) == len(b["scores"]) > 0
    np.testing.assert_allclose(b["ellipses"], a["ellipses"], atol=1e-3)
