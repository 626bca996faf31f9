"""The one builder of every detector architecture of the project (``ModelConfig.architecture``).

Each architecture turns its :class:`detector.config.ModelConfig` into explicit constructor arguments
in its own ``from_config`` (Detectron2's idea): :meth:`detector.model.EllipseRCNN.from_config` for
Ellipse R-CNN, :class:`detector.baselines.MaskRCNNEllipseBaseline` for the two Mask R-CNN baselines
(torchvision's ``MaskRCNN`` built from explicit parts). The parts they share (ResNet + FPN, RPN,
strides) are :func:`detector.model.build_backbone`, :func:`detector.model.build_rpn` and
:func:`detector.model.backbone_strides`.
"""
from __future__ import annotations

from torch import nn

from .baselines import MaskRCNNEllipseBaseline
from .config import ModelConfig
from .model import EllipseRCNN

ELLIPSE_RCNN = "ellipse_rcnn"
MASK_RCNN_PLUS = "mask_rcnn_plus"  # Mask R-CNN+: trained on whole objects, ellipse = MVEE of the mask
MASK_RCNN_VISIBLE = "mask_rcnn_visible"  # Mask R-CNN*: trained on the visible parts
ARCHITECTURES = (ELLIPSE_RCNN, MASK_RCNN_PLUS, MASK_RCNN_VISIBLE)


def build_detector(config: ModelConfig) -> nn.Module:
    """The detector that ``config.architecture`` names, randomly initialised.

    ``"ellipse_rcnn"``: :class:`detector.model.EllipseRCNN`; ``"mask_rcnn_plus"``: Mask R-CNN+;
    ``"mask_rcnn_visible"``: Mask R-CNN*. ``ValueError`` for another name.
    """
    arch = getattr(config, "architecture", ELLIPSE_RCNN)
    if arch == ELLIPSE_RCNN:
        return EllipseRCNN.from_config(config)
    if arch == MASK_RCNN_PLUS:
        return MaskRCNNEllipseBaseline(config, "whole")
    if arch == MASK_RCNN_VISIBLE:
        return MaskRCNNEllipseBaseline(config, "visible")
    raise ValueError(f"unknown architecture {arch!r}: expected one of {', '.join(ARCHITECTURES)}")
