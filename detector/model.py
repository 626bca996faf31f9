"""Ellipse R-CNN (the paper's Sec. IV) built from torchvision's R-CNN parts.

Pipeline: GeneralizedRCNNTransform (resize so the longer side is ``image_size``, fixed ImageNet
normalisation) -> ResNet + FPN (random init) -> RPN trained on the *visible* boxes -> RoIHeads
sampling -> box head on the proposals' 7x7 RoIs = feature-region refinement (refined visible
box) -> extended square Q around the refined box (the proposal with ``refine_region=False``)
-> RoIAlign over Q at 14x14 and 7x7 with zero padding outside the visible box -> EllipseHead
(U-Net occlusion head, ellipse regressor, attention, classifier on [f_c, f_e]).

The classifier of the ellipse stage gives the detection score (the paper: classification on the
refined region); the box head only regresses the refinement. At inference, NMS
(``torchvision.ops.batched_nms``) runs on the refined visible boxes, "the same strategy for NMS
... applied to the predicted regions", and each kept region carries its ellipse.

One object class (``num_classes == 2``: background + object), as in all the paper's datasets.
"""
from __future__ import annotations

import torch
from torch import Tensor, nn
from torchvision.models import resnet
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.backbone_utils import BackboneWithFPN
from torchvision.models.detection.roi_heads import RoIHeads, fastrcnn_loss
from torchvision.models.detection.rpn import RegionProposalNetwork, RPNHead
from torchvision.models.detection.transform import GeneralizedRCNNTransform
from torchvision.ops import batched_nms, clip_boxes_to_image
from torchvision.ops.feature_pyramid_network import LastLevelMaxPool

from .angle_vector import with_vector_angle
from .config import ModelConfig
from .ellipse_coder import EllipseCoder, boxes_to_squares
from .ellipse_refinement import ellipse_code, refine_ellipses
from .ellipse_roi import FixedScaleRoIAlign, SquareRoIAlign, visible_ellipse_targets
from .heads import EllipseHead, EllipseRefinerHead, PixelRefinerHead, RefinementBoxHead, RescoringHead
from .losses import (angle_vector_loss, ellipse_offset_residuals, ellipse_regression_loss, laplace_nll_loss,
                     occlusion_loss)
from .targets import check_targets

IMAGE_MEAN = [0.485, 0.456, 0.406]
IMAGE_STD = [0.229, 0.224, 0.225]
MIN_BOX_SIDE = 1.0  # px; refined boxes are kept at least this wide and high


class InputTransform(GeneralizedRCNNTransform):
    """torchvision's normalise / batch transform; resizes so the longer side is ``image_size``, or,
    with ``image_size == 0`` (native scale), leaves every image at the size it is given."""

    def __init__(self, image_size: int):
        self.native = int(image_size) <= 0
        size = max(1, int(image_size))
        super().__init__(size, size, IMAGE_MEAN, IMAGE_STD)

    def resize(self, image: Tensor, target: dict[str, Tensor] | None = None):
        if self.native:
            return image, target
        return super().resize(image, target)


def build_backbone(config: ModelConfig) -> tuple[BackboneWithFPN, list[str]]:
    """ResNet (``weights=None``, trainable BatchNorm) up to ``layer{backbone_last_layer}`` + FPN
    with ``fpn_channels`` and a max-pool level. Returns the backbone and the RoI feature names."""
    if not hasattr(resnet, config.backbone):
        raise ValueError(f"unknown backbone {config.backbone!r} (a torchvision resnet name)")
    if not 1 <= config.backbone_last_layer <= 4:
        raise ValueError(f"backbone_last_layer must be 1..4, got {config.backbone_last_layer}")
    body = getattr(resnet, config.backbone)(weights=None, norm_layer=nn.BatchNorm2d)
    layers = list(range(1, config.backbone_last_layer + 1))
    stage2 = body.inplanes // 8
    return_layers = {f"layer{k}": str(i) for i, k in enumerate(layers)}
    in_channels = [stage2 * 2 ** (k - 1) for k in layers]
    backbone = BackboneWithFPN(body, return_layers, in_channels, config.fpn_channels, extra_blocks=LastLevelMaxPool())
    return backbone, [str(i) for i in range(len(layers))]


def backbone_strides(config: ModelConfig) -> list[int]:
    """Pixel strides of the RoI feature maps of :func:`build_backbone` (``layer{k}``: 2^(k+1))."""
    return [2 ** (k + 1) for k in range(1, config.backbone_last_layer + 1)]


def build_rpn(config: ModelConfig, channels: int, num_levels: int) -> RegionProposalNetwork:
    if len(config.anchor_sizes) != num_levels:
        raise ValueError(f"anchor_sizes needs one entry per FPN level ({num_levels}), got {len(config.anchor_sizes)}")
    anchors = AnchorGenerator(tuple(tuple(s) for s in config.anchor_sizes),
                              (tuple(config.anchor_aspect_ratios),) * num_levels)
    head = RPNHead(channels, anchors.num_anchors_per_location()[0])
    return RegionProposalNetwork(
        anchors, head, fg_iou_thresh=0.7, bg_iou_thresh=0.3,
        batch_size_per_image=config.rpn_batch_size_per_image, positive_fraction=0.5,
        pre_nms_top_n=dict(training=config.rpn_pre_nms_top_n_train, testing=config.rpn_pre_nms_top_n_test),
        post_nms_top_n=dict(training=config.rpn_post_nms_top_n_train, testing=config.rpn_post_nms_top_n_test),
        nms_thresh=0.7)


class EllipseRoIHeads(RoIHeads):
    """torchvision RoIHeads (sampling, box coder, fastrcnn_loss) extended by the ellipse stage."""

    def __init__(self, box_roi_pool: FixedScaleRoIAlign, box_head: RefinementBoxHead, square_pool: SquareRoIAlign,
                 ellipse_head: EllipseHead, coder: EllipseCoder, *, refine_region: bool, angle_rectification: bool,
                 ellipse_loss_weight: float, occlusion_loss_weight: float, score_logit_shift: float,
                 box_batch_size_per_image: int, score_thresh: float, nms_thresh: float, detections_per_img: int,
                 angle_vector_loss_weight: float = 1.0, rescorer: RescoringHead | None = None,
                 refiner: EllipseRefinerHead | None = None):
        """``box_roi_pool`` / ``box_head``: the feature-region refinement on the proposals' RoIs;
        ``square_pool``: RoIAlign over the extended squares Q (or the resized boxes); ``coder``: the
        ellipse offsets (six, or five with delta_s held at 0). ``refine_region`` (R): the ellipse
        stage pools the refined visible box, else the proposal. ``angle_rectification``: rho of
        Eq. 10 in L_e. The loss weights multiply L_e, L_occl and the angle-vector loss of the head's
        optional doubled-angle readout (:mod:`detector.angle_vector`); ``score_logit_shift`` is the
        calibration of the score sigmoid(z - shift); ``rescorer``: the optional second-stage re-scorer
        of the final detections (score sigmoid(z - shift + delta), :mod:`detector.rescoring`); ``refiner``:
        the optional second-stage refinement of their ellipses (:mod:`detector.ellipse_refinement`); the
        rest are torchvision's RoIHeads settings."""
        super().__init__(box_roi_pool, box_head, None, fg_iou_thresh=0.5, bg_iou_thresh=0.5,
                         batch_size_per_image=box_batch_size_per_image, positive_fraction=0.25,
                         bbox_reg_weights=None, score_thresh=score_thresh, nms_thresh=nms_thresh,
                         detections_per_img=detections_per_img)
        self.square_pool = square_pool
        self.ellipse_head = ellipse_head
        self.coder = coder
        self.refine_region = bool(refine_region)
        self.angle_rectification = bool(angle_rectification)
        self.ellipse_loss_weight = float(ellipse_loss_weight)
        self.occlusion_loss_weight = float(occlusion_loss_weight)
        self.angle_vector_loss_weight = float(angle_vector_loss_weight)
        self.score_logit_shift = float(score_logit_shift)
        self.rescorer = rescorer
        self.refiner = refiner
        # True: each detection dict also carries the second-stage heads' input, its logit before the
        # correction and its square Q (``rescoring_inputs`` (N, 2C, 7, 7), ``base_logits`` (N,),
        # ``squares`` (N, 3)), for fitting the re-scorer and the refiner
        self.record_rescoring_inputs = False

    @classmethod
    def from_config(cls, config: ModelConfig, channels: int, featmap_names: list[str]) -> "EllipseRoIHeads":
        """The RoI heads that ``config`` describes, over FPN maps ``featmap_names`` of ``channels`` channels."""
        strides = backbone_strides(config)
        box_pool = FixedScaleRoIAlign(featmap_names, config.box_roi_size, 2, strides)
        box_head = RefinementBoxHead(channels, config.box_roi_size, config.representation_size, config.num_classes)
        square_pool = SquareRoIAlign(featmap_names, config.ellipse_roi_sizes, config.zero_padding, strides,
                                     square=config.feature_region == "extended_square")
        return cls(box_pool, box_head, square_pool, EllipseHead.from_config(config, channels),
                   EllipseCoder(config.visibility_scale), refine_region=config.refine_region,
                   angle_rectification=config.angle_rectification, ellipse_loss_weight=config.ellipse_loss_weight,
                   occlusion_loss_weight=config.occlusion_loss_weight, score_logit_shift=config.score_logit_shift,
                   box_batch_size_per_image=config.box_batch_size_per_image, score_thresh=config.score_thresh,
                   nms_thresh=config.nms_thresh, detections_per_img=config.detections_per_img,
                   angle_vector_loss_weight=config.angle_vector_loss_weight,
                   rescorer=RescoringHead(channels) if config.rescoring_head else None,
                   refiner=EllipseRefinerHead(channels) if config.ellipse_refiner_head else None)

    def refined_boxes(self, box_regression: Tensor, proposals: list[Tensor],
                      image_shapes: list[tuple[int, int]]) -> list[Tensor]:
        """The refined visible boxes (class 1 deltas on the proposals), clipped, detached."""
        boxes = self.box_coder.decode(box_regression.detach(), proposals)[:, 1]
        out = []
        for b, shape in zip(boxes.split([len(p) for p in proposals]), image_shapes):
            b = clip_boxes_to_image(b, shape)
            x1 = torch.maximum(b[:, 2], b[:, 0] + MIN_BOX_SIDE)
            y1 = torch.maximum(b[:, 3], b[:, 1] + MIN_BOX_SIDE)
            out.append(torch.stack([b[:, 0], b[:, 1], x1, y1], dim=1))
        return out

    def forward(self, features: dict[str, Tensor], proposals: list[Tensor], image_shapes: list[tuple[int, int]],
                targets: list[dict[str, Tensor]] | None = None):
        if self.training:
            proposals, matched_idxs, labels, regression_targets = self.select_training_samples(proposals, targets)
        box_regression = self.box_head(self.box_roi_pool(features, proposals, image_shapes))
        refined = self.refined_boxes(box_regression, proposals, image_shapes)
        regions = refined if self.refine_region else [p.detach() for p in proposals]
        (f14, f7), squares_xyxy = self.square_pool(features, regions, image_shapes)
        out = self.ellipse_head(f14, f7)
        out["offsets"] = self.coder.hold(out["offsets"])
        all_regions = torch.cat(regions)
        squares = boxes_to_squares(all_regions)

        if self.training:
            loss_cls, loss_box = fastrcnn_loss(out["class_logits"], box_regression, labels, regression_targets)
            labels_all = torch.cat(labels)
            pos = torch.where(labels_all > 0)[0]
            gt_ell, ell_known, angle_known = matched_ellipse_targets(targets, matched_idxs, all_regions.dtype)
            # box-only objects (no ellipse annotation) train the RPN, box head and classifier only;
            # circles (a == b) have no angle: their delta_Theta term is left out of L_e and L_sigma
            pos = pos[ell_known[pos]]
            gt_pos = gt_ell[pos]
            target_offsets = self.coder.encode(gt_pos, squares[pos])
            pred_offsets = out["offsets"][pos]
            term_mask = torch.ones_like(target_offsets, dtype=torch.bool)
            term_mask[:, -1] = angle_known[pos]
            n = labels_all.numel()
            rectify = self.angle_rectification
            losses = {"loss_classifier": loss_cls, "loss_box_reg": loss_box,
                      "loss_ellipse": self.ellipse_loss_weight * ellipse_regression_loss(
                          pred_offsets, target_offsets, n, rectify, term_mask)}
            if "mask_logits" in out:
                size = self.square_pool.output_sizes[0]
                grid = squares_xyxy if self.square_pool.square else all_regions
                mask_t = visible_ellipse_targets(gt_pos, all_regions[pos], grid[pos], size)
                losses["loss_occlusion"] = self.occlusion_loss_weight * occlusion_loss(out["mask_logits"][pos], mask_t)
            if "angle_vector" in out:
                losses["loss_angle_vector"] = self.angle_vector_loss_weight * angle_vector_loss(
                    out["angle_vector"][pos], gt_pos, angle_known[pos], n)
            if "laplace_scales" in out:
                resid = ellipse_offset_residuals(pred_offsets, target_offsets, rectify)
                losses["loss_sigma"] = laplace_nll_loss(resid, out["laplace_scales"][pos], n, term_mask)
            return [], losses
        return self.postprocess(out, refined, regions, squares, f14, f7), {}

    def postprocess(self, out: dict[str, Tensor], refined: list[Tensor], regions: list[Tensor],
                    squares: Tensor, f14: Tensor, f7: Tensor) -> list[dict[str, Tensor]]:
        """Per image: the detections above ``score_thresh`` after NMS (by the classifier's score), at
        most ``detections_per_img``; with a re-scorer their scores are then its corrected ones, with a
        refiner their ellipses its refined ones (and ``head_ellipses`` the ellipse head's own)."""
        logits = out["class_logits"]
        # = softmax(logits)[:, 1] for score_logit_shift 0 (two classes)
        z = logits[:, 1] - logits[:, 0] - self.score_logit_shift
        scores = torch.sigmoid(z)
        offsets = out["offsets"]
        if "angle_vector" in out:  # the doubled-angle readout gives Theta (detector.angle_vector)
            offsets = with_vector_angle(offsets, out["angle_vector"])
        ellipses = self.coder.decode(offsets, squares)
        sigmas = self.coder.sigmas(out["offsets"], out["laplace_scales"], squares) if "laplace_scales" in out else None
        counts = [len(r) for r in regions]
        results = []
        start = 0
        for boxes, cnt in zip(refined, counts):
            sl = slice(start, start + cnt)
            start += cnt
            sc, el = scores[sl], ellipses[sl]
            keep = torch.where(sc > self.score_thresh)[0]
            keep = keep[batched_nms(boxes[keep], sc[keep], torch.ones_like(keep), self.nms_thresh)]
            keep = keep[: self.detections_per_img]
            det = {"boxes": boxes[keep], "scores": sc[keep], "ellipses": el[keep],
                   "labels": torch.ones(len(keep), dtype=torch.int64, device=boxes.device)}
            if self.rescorer is not None or self.refiner is not None or self.record_rescoring_inputs:
                idx = keep + sl.start
                x = RescoringHead.inputs(f14[idx], f7[idx])
                if self.record_rescoring_inputs:
                    det["rescoring_inputs"], det["base_logits"], det["squares"] = x, z[idx], squares[idx]
                if self.rescorer is not None and len(idx):
                    det["scores"] = torch.sigmoid(z[idx] + self.rescorer(x).to(z.dtype))
                if self.refiner is not None:
                    # the ellipse head's own ellipses stay beside the refined ones: inference decides
                    # with them which detections are one object and what scale an image needs
                    det["head_ellipses"] = el[keep]
                    if len(idx):
                        q = squares[idx]
                        det["ellipses"] = refine_ellipses(el[keep], q, self.refiner(x, ellipse_code(el[keep], q)))
            if sigmas is not None:
                det["sigmas"] = sigmas[sl][keep]
            results.append(det)
        return results


def matched_ellipse_targets(targets: list[dict[str, Tensor]], matched_idxs: list[Tensor],
                            dtype: torch.dtype) -> tuple[Tensor, Tensor, Tensor]:
    """Per sampled RoI (all images concatenated): the matched object's whole ellipse (N, 5), whether
    it has one (``ellipse_known``, False for box-only annotations) and whether its angle is defined
    (``angle_known``, False for circles). Targets without the optional ``ellipse_known`` /
    ``angle_known`` (N,) bool entries count as known. Unknown ellipses are replaced by a harmless
    unit circle, so no NaN reaches a loss even where it is masked out."""
    ell, known, angle = [], [], []
    for t, idx in zip(targets, matched_idxs):
        e = t["ellipses"].to(dtype)
        k = t.get("ellipse_known", torch.ones(len(e), dtype=torch.bool, device=e.device))
        a = t.get("angle_known", torch.ones(len(e), dtype=torch.bool, device=e.device))
        if e.numel() == 0:  # no objects: every RoI is background, its values are never used
            e, k, a = e.new_tensor([[0.0, 0.0, 1.0, 1.0, 0.0]]), k.new_zeros(1), a.new_zeros(1)
        ok = k & torch.isfinite(e).all(dim=1)
        e = torch.where(ok[:, None], e, e.new_tensor([0.0, 0.0, 1.0, 1.0, 0.0]))
        ell.append(e[idx])
        known.append(ok[idx])
        angle.append((a & ok)[idx])
    return torch.cat(ell), torch.cat(known), torch.cat(angle)


def _scale_ellipses(e: Tensor, rx: float, ry: float) -> Tensor:
    """Ellipses under an image rescale by (rx, ry) (uniform up to rounding: axes by sqrt(rx ry))."""
    r = (rx * ry) ** 0.5
    return torch.cat([e[:, :1] * rx, e[:, 1:2] * ry, e[:, 2:4] * r, e[:, 4:]], dim=1)


class EllipseRCNN(nn.Module):
    """Ellipse R-CNN. ``forward(images, targets=None)``:

    * training: ``images`` list of ``(3, H, W)`` float in [0, 1]; ``targets`` per image
      ``boxes`` (N, 4) visible boxes xyxy px, ``labels`` (N,) int64 (all 1), ``ellipses`` (N, 5)
      whole ellipses. Returns a dict of scalar losses: ``loss_objectness``, ``loss_rpn_box_reg``,
      ``loss_classifier``, ``loss_box_reg``, ``loss_ellipse``, ``loss_occlusion`` (occlusion head)
      ``loss_sigma`` (``predict_sigma``) and ``loss_angle_vector`` (``angle_vector_head``); the total
      loss is their sum.
    * eval: a list of dicts per image: ``boxes`` (N, 4) refined visible boxes, ``ellipses`` (N, 5)
      normalised, ``scores`` (N,), ``labels`` (N,), ``sigmas`` (N, 5) 1-sigma in px/rad when
      ``predict_sigma``; all in the input image's pixels.
    """

    def __init__(self, config: ModelConfig | None = None, *, transform: InputTransform | None = None,
                 backbone: BackboneWithFPN | None = None, rpn: RegionProposalNetwork | None = None,
                 roi_heads: EllipseRoIHeads | None = None, pixel_refiner: PixelRefinerHead | None = None):
        """Either ``EllipseRCNN(config)`` (the parts :meth:`parts_from_config` builds) or the explicit
        parts (Detectron2's ``@configurable`` in both forms). ``config`` is kept only as the record
        of what was built (weights files store it); ``forward`` never reads it."""
        super().__init__()
        parts = {"transform": transform, "backbone": backbone, "rpn": rpn, "roi_heads": roi_heads}
        if all(v is None for v in parts.values()):
            if config is None:
                raise ValueError("EllipseRCNN needs a ModelConfig or its parts")
            parts = self.parts_from_config(config)
        elif any(v is None for v in parts.values()):
            raise ValueError(f"EllipseRCNN needs all four parts, missing {[k for k, v in parts.items() if v is None]}")
        self.config = config
        self.transform = parts["transform"]
        self.backbone = parts["backbone"]
        self.rpn = parts["rpn"]
        self.roi_heads = parts["roi_heads"]
        # beyond the paper: the refinement from the input image's pixels (detector.pixel_refinement); it
        # needs the input image at its own resolution, so forward never runs it: EllipseDetector does
        self.pixel_refiner = pixel_refiner if pixel_refiner is not None else (
            PixelRefinerHead() if config is not None and config.pixel_refiner_head else None)

    @staticmethod
    def parts_from_config(config: ModelConfig) -> dict[str, nn.Module]:
        """The parts of Ellipse R-CNN as ``config`` describes them, randomly initialised (no weights
        are downloaded): ``transform``, ``backbone``, ``rpn``, ``roi_heads``."""
        if config.num_classes != 2:
            raise ValueError("Ellipse R-CNN here detects one object class: num_classes must be 2")
        if len(config.ellipse_roi_sizes) != 2:
            raise ValueError("ellipse_roi_sizes must be two sizes (the U-Net's 14x14 and 7x7 inputs)")
        big, small = config.ellipse_roi_sizes
        if big != 2 * small:
            raise ValueError(f"ellipse_roi_sizes must be (2n, n) for the U-Net, got {config.ellipse_roi_sizes}")
        transform = InputTransform(config.image_size)
        backbone, names = build_backbone(config)
        rpn = build_rpn(config, config.fpn_channels, len(names) + 1)
        roi_heads = EllipseRoIHeads.from_config(config, config.fpn_channels, names)
        return {"transform": transform, "backbone": backbone, "rpn": rpn, "roi_heads": roi_heads}

    @classmethod
    def from_config(cls, config: ModelConfig) -> "EllipseRCNN":
        """Ellipse R-CNN as ``config`` describes it, randomly initialised."""
        return cls(config, **cls.parts_from_config(config))

    def forward(self, images: list[Tensor], targets: list[dict[str, Tensor]] | None = None):
        if self.training:
            if targets is None:
                raise ValueError("training mode needs targets")
            check_targets(targets, len(images))
        original_sizes = [tuple(img.shape[-2:]) for img in images]
        image_list, targets_t = self.transform(images, targets)
        ratios = [(s[1] / o[1], s[0] / o[0]) for s, o in zip(image_list.image_sizes, original_sizes)]
        if targets_t is not None:
            for t, (rx, ry) in zip(targets_t, ratios):
                t["ellipses"] = _scale_ellipses(t["ellipses"].to(torch.float32), rx, ry)
        features = self.backbone(image_list.tensors)
        proposals, rpn_losses = self.rpn(image_list, features, targets_t)
        detections, roi_losses = self.roi_heads(features, proposals, image_list.image_sizes, targets_t)
        if self.training:
            return {**rpn_losses, **roi_losses}
        detections = self.transform.postprocess(detections, image_list.image_sizes, original_sizes)
        for d, (rx, ry) in zip(detections, ratios):
            d["ellipses"] = _scale_ellipses(d["ellipses"], 1 / rx, 1 / ry)
            if "sigmas" in d:
                d["sigmas"] = _scale_ellipses(d["sigmas"], 1 / rx, 1 / ry)
        return detections


def build_model(config: ModelConfig) -> EllipseRCNN:
    """Ellipse R-CNN with random initialisation (no pretrained weights are downloaded); every
    architecture: :func:`detector.build.build_detector`."""
    return EllipseRCNN.from_config(config)
