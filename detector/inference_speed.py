"""Inference-only rewrites of a loaded detector that change its speed, not its outputs.

* **BatchNorm folding**: in eval mode every BatchNorm of the ResNet body is an affine map of its
  conv's output, so it is folded into the conv's weights and bias (``fuse_conv_bn_eval``) and
  replaced by an identity: one pass over each feature map less.
* **channels_last**: the convolution weights are stored NHWC, which oneDNN's CPU kernels run
  faster than NCHW.

Outputs agree with the plain model to float32 rounding (about 1e-5 px on the ellipses). On this
2-core CPU the two together take about a quarter off a 500x320 forward pass. Only for a model that
will not be trained again: :func:`prepare_for_inference` changes it in place.
"""
from __future__ import annotations

import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

#: (conv, norm) attribute pairs of torchvision's BasicBlock and Bottleneck
_BLOCK_PAIRS = (("conv1", "bn1"), ("conv2", "bn2"), ("conv3", "bn3"))


def _fold(owner: nn.Module, conv_name: str, bn_name: str) -> None:
    conv, bn = getattr(owner, conv_name), getattr(owner, bn_name)
    if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
        setattr(owner, conv_name, fuse_conv_bn_eval(conv, bn))
        setattr(owner, bn_name, nn.Identity())


def fold_resnet_batch_norms(body: nn.Module) -> int:
    """Fold every BatchNorm of a torchvision ResNet body (stem, blocks, downsample branches) into
    its convolution, in place; returns how many were folded. The body must be in eval mode."""
    if body.training:
        raise ValueError("BatchNorm folding needs the model in eval mode")
    before = sum(isinstance(m, nn.BatchNorm2d) for m in body.modules())
    if hasattr(body, "conv1") and hasattr(body, "bn1"):
        _fold(body, "conv1", "bn1")
    for name, layer in body.named_children():
        if not name.startswith("layer"):
            continue
        for block in layer:
            for conv_name, bn_name in _BLOCK_PAIRS:
                if hasattr(block, conv_name) and hasattr(block, bn_name):
                    _fold(block, conv_name, bn_name)
            ds = getattr(block, "downsample", None)
            if isinstance(ds, nn.Sequential) and len(ds) == 2:
                _fold(ds, "0", "1")
    return before - sum(isinstance(m, nn.BatchNorm2d) for m in body.modules())


def prepare_for_inference(model: nn.Module) -> nn.Module:
    """``model`` in eval mode with its ResNet's BatchNorms folded and its weights channels_last
    (in place; also returned). Any detector of :func:`detector.build.build_detector`."""
    model.eval()
    owner = getattr(model, "mask_rcnn", model)
    body = getattr(getattr(owner, "backbone", None), "body", None)
    if body is not None:
        fold_resnet_batch_norms(body)
    return model.to(memory_format=torch.channels_last)
