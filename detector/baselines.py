"""The paper's 2D baselines built on torchvision's Mask R-CNN, and the detector dispatcher.

* **Mask R-CNN+** (Sec. V-D): "we fit ellipses directly from the mask outputs of
  Mask R-CNN (trained on the regions of whole objects) using the method of
  minimum volume enclosing ellipsoid in 2D". Trained on the *whole* objects: the
  box is the whole ellipse's bounding box (Eq. 4, ``ellipse_bbox``) clipped to
  the image, the mask the whole ellipse rasterised (pixel centres inside, as
  ``quadric_slam.iou.rasterize_ellipse``) and so cut at the image border (the
  paper's appendix: "we keep the ellipse pixels that are within the image
  boundaries"). At inference each predicted mask (probability >= 0.5) becomes an
  ellipse by the MVEE of its pixel centres (:mod:`detector.mvee`).
* **Mask R-CNN*** (Appendix "Training Mask R-CNN on Visible Parts"): the same
  network trained on the *visible* parts: the visible boxes and visible masks
  (``targets["masks"]`` when the caller gives them, else the whole-ellipse mask
  cut to the visible box). Its ellipses are the MVEE of its (visible) masks.

Both follow Ellipse R-CNN's interface (:class:`detector.model.EllipseRCNN`), so
the same training loop, inference wrapper and evaluation drive them: targets
per image ``boxes`` (N, 4) visible xyxy, ``labels`` (N,), ``ellipses`` (N, 5)
whole objects (optional ``masks`` (N, H, W) visible masks); in eval mode per
image ``boxes``, ``scores``, ``labels``, ``masks`` (N, 1, H, W) probabilities and
``ellipses`` (N, 5), in the input image's pixels. Detections whose thresholded
mask is empty have no ellipse and are dropped.

The network is as lean as Ellipse R-CNN's and built from the same parts:
``detector.model.build_backbone`` (ResNet-18 to layer3 + 64-channel FPN, random
init), ``detector.model.build_rpn`` (anchors, proposal counts), the same
resize/normalisation transform and RoI sampling settings from
:class:`detector.config.ModelConfig`; box head TwoMLPHead(``representation_size``)
on 7x7 RoIs; mask head: 4 conv layers of ``fpn_channels`` channels on 14x14
RoIs (torchvision's MaskRCNNHeads, 256 channels in the paper's 256-channel FPN:
we keep the head as wide as the FPN) and a 28x28 mask predictor.

Predicted masks are pasted into the image by :func:`paste_masks_pixel_centers`,
the exact inverse of how torchvision makes the mask targets (its own paste is
half a pixel off against them). The transform's resize of boxes (``u * s``) is
the one of torchvision; our dataset and inference feed images already at
``image_size``, where it is the identity.

:func:`detector.build.build_detector` builds whichever ``config.architecture`` names.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
from torchvision.models.detection.mask_rcnn import MaskRCNN, MaskRCNNHeads, MaskRCNNPredictor
from torchvision.models.detection.transform import resize_boxes

from quadric_slam.errors import GeometryError

from .config import ModelConfig
from .ellipse_roi import FixedScaleRoIAlign
from .model import IMAGE_MEAN, IMAGE_STD, InputTransform, backbone_strides, build_backbone, build_rpn
from .mvee import DEFAULT_TOLERANCE, masks_to_ellipses
from .targets import check_targets

MASK_THRESHOLD = 0.5  # predicted mask probability -> mask pixel
MASK_ROI_SIZE = 14  # RoIAlign size of the mask head (torchvision / Matterport default)
MASK_HEAD_LAYERS = 4  # conv layers of the mask head
# Objects whose box, after clipping to the image, is thinner than this (px) are left out of training.
MIN_TARGET_BOX_SIDE = 1e-3


# ----------------------------------------------------------------------------- target geometry (torch)


def ellipse_bboxes(ellipses: Tensor) -> Tensor:
    """Whole-ellipse bounding boxes ``(N, 4)`` xyxy (Eq. 4), as ``quadric_slam.ellipse.ellipse_bbox``."""
    c, s = torch.cos(ellipses[:, 4]), torch.sin(ellipses[:, 4])
    a2, b2 = ellipses[:, 2] ** 2, ellipses[:, 3] ** 2
    hx = torch.sqrt(a2 * c * c + b2 * s * s)
    hy = torch.sqrt(a2 * s * s + b2 * c * c)
    return torch.stack([ellipses[:, 0] - hx, ellipses[:, 1] - hy, ellipses[:, 0] + hx, ellipses[:, 1] + hy], dim=1)


def clip_boxes_to_extent(boxes: Tensor, width: int, height: int) -> Tensor:
    """Clip xyxy boxes to the image's extent ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``.

    Pixel centres are at integer coordinates (DESIGN.md), so the image's edge is
    half a pixel outside the first and last centres (as ``detector.augment.clip_boxes``).
    """
    lo = boxes.new_tensor([-0.5, -0.5, -0.5, -0.5])
    hi = boxes.new_tensor([width - 0.5, height - 0.5, width - 0.5, height - 0.5])
    return torch.minimum(torch.maximum(boxes, lo), hi)


def rasterize_ellipses(ellipses: Tensor, width: int, height: int) -> Tensor:
    """Boolean masks ``(N, H, W)``: pixels whose centre lies inside or on each ellipse.

    The torch twin of ``quadric_slam.iou.rasterize_ellipse`` (pixel centres at
    integer coordinates), all ellipses and pixels at once, on the ellipses' device.
    Evaluated in the ellipse's own frame, ``(x'/a)^2 + (y'/b)^2 <= 1``, which is
    well conditioned in float32.
    """
    e = ellipses.to(torch.float32)
    u = torch.arange(width, dtype=torch.float32, device=e.device)[None, None, :]
    v = torch.arange(height, dtype=torch.float32, device=e.device)[None, :, None]
    du = u - e[:, 0, None, None]
    dv = v - e[:, 1, None, None]
    c, s = torch.cos(e[:, 4])[:, None, None], torch.sin(e[:, 4])[:, None, None]
    x = (du * c + dv * s) / e[:, 2, None, None]
    y = (dv * c - du * s) / e[:, 3, None, None]
    return x * x + y * y <= 1.0


def boxes_pixel_mask(boxes: Tensor, width: int, height: int) -> Tensor:
    """Boolean masks ``(N, H, W)``: pixels whose centre lies inside each xyxy box (edges included)."""
    u = torch.arange(width, dtype=boxes.dtype, device=boxes.device)[None, None, :]
    v = torch.arange(height, dtype=boxes.dtype, device=boxes.device)[None, :, None]
    b = boxes[:, :, None, None]
    return (u >= b[:, 0]) & (u <= b[:, 2]) & (v >= b[:, 1]) & (v <= b[:, 3])


def whole_object_targets(target: dict[str, Tensor], width: int, height: int) -> dict[str, Tensor]:
    """Mask R-CNN+ targets: whole boxes (ellipse bbox clipped to the image) and whole masks.

    Objects left with a degenerate box or no mask pixel inside the image are dropped.
    """
    ellipses = target["ellipses"].to(torch.float32)
    boxes = clip_boxes_to_extent(ellipse_bboxes(ellipses), width, height)
    masks = rasterize_ellipses(ellipses, width, height)
    keep = ((boxes[:, 2] - boxes[:, 0]) > MIN_TARGET_BOX_SIDE) & ((boxes[:, 3] - boxes[:, 1]) > MIN_TARGET_BOX_SIDE)
    keep &= masks.flatten(1).any(dim=1)
    if "ellipse_known" in target:  # box-only annotations have no whole object to learn
        keep &= target["ellipse_known"]
    return {"boxes": boxes[keep], "labels": target["labels"][keep], "masks": masks[keep].to(torch.uint8)}


def visible_part_targets(target: dict[str, Tensor], width: int, height: int) -> dict[str, Tensor]:
    """Mask R-CNN* targets: the visible boxes and visible masks.

    The visible mask is ``target["masks"]`` when given, else the whole ellipse's
    mask cut to the visible box (pixel centres inside both).
    """
    boxes = target["boxes"].to(torch.float32)
    if "masks" in target:
        masks = target["masks"].to(torch.bool)
        if masks.shape != (boxes.shape[0], height, width):
            raise ValueError(f"targets 'masks' must be (N, {height}, {width}), got {tuple(masks.shape)}")
    else:
        masks = rasterize_ellipses(target["ellipses"], width, height) & boxes_pixel_mask(boxes, width, height)
    return {"boxes": boxes, "labels": target["labels"], "masks": masks.to(torch.uint8)}


# ----------------------------------------------------------------------------- mask pasting


def paste_masks_pixel_centers(masks: Tensor, boxes: Tensor, image_size: tuple[int, int]) -> Tensor:
    """Paste ``M x M`` box-relative masks ``(N, 1, M, M)`` into ``(N, 1, H, W)`` images.

    The inverse of how the mask targets are made (``roi_align`` with
    ``aligned=False`` in torchvision's ``project_masks_on_boxes``: mask cell ``j``
    holds the image at ``x0 + (j + 0.5) (x1 - x0) / M``, pixel centres at integer
    coordinates): the pixel at ``(u, v)`` inside the box takes the mask bilinearly
    interpolated at ``j = (u - x0) M / (x1 - x0) - 0.5`` (edge cells extended to the
    box edge), pixels whose centre is outside the box get 0. torchvision's own
    ``paste_masks_in_image`` (integer boxes, width ``x1 - x0 + 1``) shifts masks by
    -0.5 px and widens them by 1 px against its targets; this paste does not (the
    MVEE of pasted ideal masks comes out centred, see tests/detector/test_baselines.py).
    All detections at once (``F.grid_sample``).
    """
    h, w = int(image_size[0]), int(image_size[1])
    n = masks.shape[0]
    if n == 0:
        return masks.new_zeros((0, 1, h, w))
    b = boxes.to(masks.dtype)
    u = torch.arange(w, dtype=masks.dtype, device=masks.device)[None, None, :]
    v = torch.arange(h, dtype=masks.dtype, device=masks.device)[None, :, None]
    bw = (b[:, 2] - b[:, 0]).clamp(min=1e-6)[:, None, None]
    bh = (b[:, 3] - b[:, 1]).clamp(min=1e-6)[:, None, None]
    gx = (2.0 * (u - b[:, 0, None, None]) / bw - 1.0).expand(n, h, w)  # -1 / +1: the box's left / right edge
    gy = (2.0 * (v - b[:, 1, None, None]) / bh - 1.0).expand(n, h, w)
    pasted = F.grid_sample(masks, torch.stack([gx, gy], dim=-1), mode="bilinear", padding_mode="border",
                           align_corners=False)
    inside = (gx >= -1.0) & (gx <= 1.0) & (gy >= -1.0) & (gy <= 1.0)
    return pasted * inside[:, None].to(pasted.dtype)


class PixelCentreTransform(InputTransform):
    """torchvision's resize/normalise transform whose ``postprocess`` pastes masks with
    :func:`paste_masks_pixel_centers` (boxes mapped back as torchvision does)."""

    def postprocess(self, result, image_shapes, original_image_sizes):
        if self.training:
            return result
        for pred, im_s, o_im_s in zip(result, image_shapes, original_image_sizes):
            pred["boxes"] = resize_boxes(pred["boxes"], im_s, o_im_s)
            if "masks" in pred:
                pred["masks"] = paste_masks_pixel_centers(pred["masks"], pred["boxes"], o_im_s)
        return result


# ----------------------------------------------------------------------------- the model


class MaskRCNNEllipseBaseline(nn.Module):
    """torchvision Mask R-CNN (random init) whose masks become ellipses by the MVEE.

    ``regions="whole"``: Mask R-CNN+; ``regions="visible"``: Mask R-CNN*.
    ``forward(images, targets=None)``: training returns torchvision's loss dict
    (``loss_classifier``, ``loss_box_reg``, ``loss_mask``, ``loss_objectness``,
    ``loss_rpn_box_reg``); eval returns per image ``boxes`` (N, 4), ``scores``,
    ``labels``, ``masks`` (N, 1, H, W) and ``ellipses`` (N, 5) float32, pixels of
    the input image.
    """

    def __init__(self, config: ModelConfig, regions: str = "whole", mvee_tol: float = DEFAULT_TOLERANCE):
        super().__init__()
        if regions not in ("whole", "visible"):
            raise ValueError(f"regions must be 'whole' or 'visible', got {regions!r}")
        if config.num_classes < 2:
            raise ValueError("num_classes counts the background: it must be at least 2")
        self.config = config
        self.regions = regions
        self.mvee_tol = float(mvee_tol)
        backbone, names = build_backbone(config)
        ch = config.fpn_channels
        roi = config.box_roi_size
        self.mask_rcnn = MaskRCNN(
            backbone, num_classes=None,
            min_size=max(1, config.image_size), max_size=max(1, config.image_size),
            image_mean=IMAGE_MEAN, image_std=IMAGE_STD,
            box_roi_pool=FixedScaleRoIAlign(names, roi, 2, backbone_strides(config)),
            box_head=TwoMLPHead(ch * roi * roi, config.representation_size),
            box_predictor=FastRCNNPredictor(config.representation_size, config.num_classes),
            box_score_thresh=config.score_thresh, box_nms_thresh=config.nms_thresh,
            box_detections_per_img=config.detections_per_img,
            box_fg_iou_thresh=0.5, box_bg_iou_thresh=0.5,
            box_batch_size_per_image=config.box_batch_size_per_image, box_positive_fraction=0.25,
            mask_roi_pool=FixedScaleRoIAlign(names, MASK_ROI_SIZE, 2, backbone_strides(config)),
            mask_head=MaskRCNNHeads(ch, (ch,) * MASK_HEAD_LAYERS, 1),
            mask_predictor=MaskRCNNPredictor(ch, ch, config.num_classes),
        )
        # the RPN exactly as Ellipse R-CNN's (anchors, proposal counts, sampling)
        self.mask_rcnn.rpn = build_rpn(config, ch, len(names) + 1)
        self.mask_rcnn.transform = PixelCentreTransform(config.image_size)

    def convert_targets(self, images: list[Tensor], targets: list[dict[str, Tensor]]) -> list[dict[str, Tensor]]:
        """Our targets -> torchvision Mask R-CNN targets (whole or visible regions), per image."""
        convert = whole_object_targets if self.regions == "whole" else visible_part_targets
        return [convert(t, int(img.shape[-1]), int(img.shape[-2])) for img, t in zip(images, targets)]

    def forward(self, images: list[Tensor], targets: list[dict[str, Tensor]] | None = None):
        if self.training:
            if targets is None:
                raise ValueError("training mode needs targets")
            check_targets(targets, len(images))
            return self.mask_rcnn(images, self.convert_targets(images, targets))
        return [self.add_ellipses(d) for d in self.mask_rcnn(images)]

    def add_ellipses(self, detections: dict[str, Tensor]) -> dict[str, Tensor]:
        """Fit each thresholded mask's MVEE; drop detections whose mask is empty."""
        masks = detections["masks"][:, 0] >= MASK_THRESHOLD
        keep = masks.flatten(1).any(dim=1)
        out = {k: v[keep] for k, v in detections.items()}
        kept = masks[keep].cpu().numpy()
        try:
            ellipses = masks_to_ellipses(kept, tol=self.mvee_tol) if len(kept) else np.zeros((0, 5))
        except GeometryError as exc:  # cannot happen for non-empty masks; keep the message if it does
            raise RuntimeError(f"MVEE of a predicted mask failed: {exc}") from exc
        out["ellipses"] = torch.as_tensor(ellipses, dtype=torch.float32, device=masks.device).reshape(-1, 5)
        return out


def __getattr__(name: str):
    """``build_detector`` and the architecture names, formerly here, now in :mod:`detector.build`."""
    if name in ("build_detector", "ARCHITECTURES", "ELLIPSE_RCNN", "MASK_RCNN_PLUS", "MASK_RCNN_VISIBLE"):
        from . import build

        return getattr(build, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
