"""Configuration of Ellipse R-CNN: the architecture, its ablation switches, and training.

Stored next to the weights as JSON (``ModelConfig.to_dict``), so a weights file
always travels with the exact model that produced it.
"""
from __future__ import annotations

import math

from dataclasses import MISSING, asdict, dataclass, field, fields


def _reject_unknown_fields(cls, d: dict, what: str) -> None:
    """``ValueError`` naming the keys of ``d`` that are not fields of the dataclass ``cls``."""
    unknown = set(d) - {f.name for f in fields(cls)}
    if unknown:
        raise ValueError(f"unknown {what} config fields: {sorted(unknown)}")


#: tuple fields whose JSON value is a list of strings (the others are lists of numbers)
_STRING_LIST_FIELDS = frozenset({"init_modules"})


def _check_field_types(cls, d: dict, what: str) -> None:
    """``ValueError`` naming the first field of ``d`` whose JSON value has not the type of the field's default:
    bool for bool, an integer for int, a number for float, a string for str, a list of numbers (or of lists of
    numbers) for tuple fields. Run before the dataclass is built, so a bad config is an input error."""

    def is_num(v) -> bool:
        return isinstance(v, (int, float)) and not isinstance(v, bool) and v == v and abs(v) != float("inf")

    for f in fields(cls):
        if f.name not in d or f.default is MISSING:
            continue
        v, default = d[f.name], f.default
        if isinstance(default, bool):
            ok = isinstance(v, bool)
        elif isinstance(default, int):
            ok = isinstance(v, int) and not isinstance(v, bool) and abs(v) < 2**31
        elif isinstance(default, float):
            ok = is_num(v)
        elif isinstance(default, str):
            ok = isinstance(v, str)
        elif f.name in _STRING_LIST_FIELDS:
            ok = isinstance(v, (list, tuple)) and all(isinstance(x, str) for x in v)
        elif isinstance(default, tuple):
            ok = isinstance(v, (list, tuple)) and all(
                is_num(x) or (isinstance(x, (list, tuple)) and x and all(is_num(y) for y in x)) for x in v)
        else:
            ok = True
        if not ok:
            kind = {bool: "true or false", int: "an integer", float: "a number", str: "a string",
                    tuple: "a list of numbers"}[type(default) if type(default) in (bool, int, float, str) else tuple]
            if f.name in _STRING_LIST_FIELDS:
                kind = "a list of strings"
            raise ValueError(f"{what} config field {f.name!r} must be {kind}, got {str(v)[:40]!r}")


FEATURE_REGIONS = ("extended_square", "resized_box")


@dataclass
class ModelConfig:
    """Architecture of Ellipse R-CNN and the switches that make the paper's ablations.

    Ablations (Table SOF rows) as switches of one model:
      * Ellipse R-CNN- without R: ``refine_region=False`` (ellipse regressed from the RPN proposal's square)
      * Ellipse R-CNN- with R:    ``refine_region=True, occlusion_head=False, attention=False``
      * DeepParts+:               ``occlusion_head=True, attention=False`` (+ ``deepparts_patterns=45``)
      * SENet+:                   ``occlusion_head=False, attention=True`` (attention from refined features)
      * Ellipse R-CNN*:           ``occlusion_head=True, attention=True, concat_ellipse_features=False``
      * Ellipse R-CNN (full):     all True
    """

    # which detector: "ellipse_rcnn" (detector.model) or a 2D baseline of detector.baselines:
    # "mask_rcnn_plus" (Mask R-CNN+ : trained on whole objects, ellipse = MVEE of the mask) or
    # "mask_rcnn_visible" (Mask R-CNN*: trained on the visible parts); built by
    # detector.build.build_detector. The baselines use the backbone, FPN, RPN, RoI and
    # inference fields below and ignore the ellipse-stage ones.
    architecture: str = "ellipse_rcnn"
    # backbone and FPN
    backbone: str = "resnet18"  # torchvision resnet name
    backbone_last_layer: int = 3  # use layer1..layerN (3 -> up to layer3, stride 16)
    fpn_channels: int = 64
    # Input scale. > 0: every image is resized so that its longer side is this many pixels (the
    # first models, trained on 128 px renders). 0: native scale: the model takes images as they
    # come, and the caller (detector.inference) picks a working scale at which the objects are
    # about ``fruit_px`` across and tiles large images (``tile_size`` with ``tile_overlap``).
    image_size: int = 128
    fruit_px: float = 40.0  # object diameter (px, at the model input) the native-scale model is trained for
    # The diameter (px, at the model input) that inference brings objects to: the automatic scale
    # choice and ``--fruit-px`` scale the image so the objects are this many px across. None: fruit_px.
    # A calibration of a trained model, chosen on validation images (scripts/sweep_target_fruit_px.py).
    target_fruit_px: float | None = None
    tile_size: int = 512  # native scale: images larger than this (either side, after scaling) are tiled
    tile_overlap: int = 160  # px of overlap between tiles: more than the largest object the scale choice allows
    # RPN (trained on visible boxes)
    anchor_sizes: tuple = ((8,), (16,), (32,), (64,))
    anchor_aspect_ratios: tuple = (0.5, 1.0, 2.0)
    rpn_pre_nms_top_n_train: int = 600
    rpn_post_nms_top_n_train: int = 300
    rpn_pre_nms_top_n_test: int = 150
    rpn_post_nms_top_n_test: int = 60
    rpn_batch_size_per_image: int = 128
    # box head (feature-region refinement, Sec. IV-C)
    box_roi_size: int = 7
    box_batch_size_per_image: int = 128
    representation_size: int = 256
    # ellipse stage
    refine_region: bool = True  # R: use the refined visible box (not the proposal) as the feature region
    zero_padding: bool = True  # zero features of the square Q outside the (refined) visible box
    ellipse_roi_sizes: tuple = (14, 7)  # RoIAlign over Q at two sizes
    occlusion_head: bool = True  # O: U-Net occlusion-pattern head with L_occl
    attention: bool = True  # A: visible-part attention w_r * f_r -> f_c
    concat_ellipse_features: bool = True  # classify on [f_c, f_e] (False: Ellipse R-CNN*)
    deepparts_patterns: int = 0  # > 0: DeepParts+ variant with this many learned occlusion patterns
    predict_sigma: bool = True  # uncertainty head (Laplace NLL on the offsets), beyond the paper
    # regression strategies of Fig. 7 ((a)-(e); the defaults are the paper's (e)):
    feature_region: str = "extended_square"  # or "resized_box": RoIAlign over the box itself, resized to a square (a)
    angle_rectification: bool = True  # rho of Eq. 10 in the loss; False: the plain difference (a, b)
    # the six offsets of Eq. 7; False: the five of Eq. 6 (delta_s fixed at 0, s = 1) (a-d)
    visibility_scale: bool = True
    ellipse_loss_weight: float = 1.0
    occlusion_loss_weight: float = 1.0
    # beyond the paper: a second readout of the angle from f_e, the doubled-angle vector
    # (cos 2Theta, sin 2Theta), with no wrap at +-pi/2; when present its angle replaces pi * delta_Theta
    # in the decoded ellipse (detector.heads.EllipseHead, detector.angle_vector)
    angle_vector_head: bool = False
    angle_vector_loss_weight: float = 1.0
    # beyond the paper: a second-stage re-scorer of the final detections (a small CNN over their
    # refined region features, adding a correction to the classifier's logit); fitted on the frozen
    # detector by scripts/fit_rescorer.py, left unchanged by `detector train` (detector.rescoring)
    rescoring_head: bool = False
    # beyond the paper: a second-stage refinement of the final ellipses (a small CNN over the same
    # region features and the ellipse in its square Q, moving its centre and scaling its axes); fitted
    # on the frozen detector by scripts/fit_rescorer.py --head refiner (detector.ellipse_refinement)
    ellipse_refiner_head: bool = False
    # beyond the paper: a third stage that refines the final ellipses from crops of the input image's
    # own pixels, on images detected at a working scale <= 0.6 (detector.pixel_refinement); fitted on
    # the frozen detector by scripts/fit_pixel_refiner.py; run by detector.inference.EllipseDetector
    pixel_refiner_head: bool = False
    # inference
    # score = sigmoid(z - score_logit_shift), z the classifier's object-vs-background logit margin:
    # a calibration fitted after training (eval.score_calibration) so that 0.5 is the F1-best
    # operating point on the validation photos; 0 = the softmax of the paper
    score_logit_shift: float = 0.0
    score_thresh: float = 0.05
    nms_thresh: float = 0.5
    detections_per_img: int = 50
    num_classes: int = 2  # background + object

    def __post_init__(self) -> None:
        if self.feature_region not in FEATURE_REGIONS:
            raise ValueError(f"feature_region must be one of {FEATURE_REGIONS}, got {self.feature_region!r}")
        if not self.fruit_px > 0:
            raise ValueError(f"model config field 'fruit_px' must be a positive number, got {self.fruit_px!r}")
        t = self.target_fruit_px
        number = isinstance(t, (int, float)) and not isinstance(t, bool)
        if t is not None and not (number and math.isfinite(t) and t > 0):
            raise ValueError(f"model config field 'target_fruit_px' must be a positive number or null, got {t!r}")

    def to_dict(self) -> dict:
        d = asdict(self)
        return {k: (list(map(list, v)) if k == "anchor_sizes" else list(v) if isinstance(v, tuple) else v)
                for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        _reject_unknown_fields(cls, d, "model")
        _check_field_types(cls, d, "model")
        kw = dict(d)
        if "anchor_sizes" in kw:
            kw["anchor_sizes"] = tuple(tuple(x) for x in kw["anchor_sizes"])
        for k in ("anchor_aspect_ratios", "ellipse_roi_sizes"):
            if k in kw:
                kw[k] = tuple(kw[k])
        return cls(**kw)


@dataclass
class TrainConfig:
    """Training schedule (SGD with a step learning-rate schedule, as in the paper)."""

    model: ModelConfig = field(default_factory=ModelConfig)
    epochs: int = 10
    batch_size: int = 8
    lr: float = 0.02
    momentum: float = 0.9
    weight_decay: float = 1e-4
    lr_steps: tuple = (0.7, 0.9)  # fractions of the total iterations where lr is divided by 10
    warmup_iters: int = 200
    augment: bool = True
    seed: int = 0
    val_every_epochs: int = 1
    max_iters: int = 0  # > 0: stop after this many iterations (overrides epochs)
    num_workers: int = 0
    amp: bool = True  # mixed precision when CUDA is available
    # added for detector.train (schedule details, logging, checkpoints, augmentation ranges)
    optimizer: str = "sgd"  # "sgd" (the paper) or "adamw" (lr ~1e-3; converges faster from scratch on a CPU budget)
    lr_gamma: float = 0.1  # lr factor at each of lr_steps
    warmup_factor: float = 0.001  # linear warmup from lr * warmup_factor to lr over warmup_iters
    grad_clip_norm: float = 0.0  # > 0: clip the gradient norm (training from scratch)
    val_every_iters: int = 0  # > 0: validate every this many iterations (else every val_every_epochs)
    val_max_images: int = 200  # validation subset: the first this many images of the val set
    checkpoint_every: int = 500  # iterations between checkpoints (also written on stop / SIGINT / SIGTERM)
    log_every: int = 10  # iterations between log.jsonl training lines
    flip_prob: float = 0.5
    rotation_prob: float = 0.5
    max_rotation_deg: float = 180.0
    max_shift_frac: float = 0.1
    cache_images: bool = True  # decode each image once and keep it in memory (uint8)
    # native-scale training on crops (model.image_size == 0; detector.mixed_data)
    crop_size: int = 0  # > 0: train on crops of at most this size (px, square) at the sampled scale
    scale_jitter: tuple = (0.55, 1.8)  # scale factor on top of the one that brings a set's median object to fruit_px
    mix_weights: tuple = ()  # one weight per training set (--train-set given several times); () = equal
    samples_per_epoch: int = 0  # > 0: the virtual epoch length of the mixture (else the sum of the set sizes)
    photometric: bool = False  # camera-level appearance jitter: white balance, exposure, noise, blur, JPEG
    init_weights: str = ""  # start from these weights (.safetensors of the same architecture), not random
    # () = every tensor of init_weights (same architecture, strict). Else only these parts, e.g.
    # ("backbone", "rpn"): the ResNet+FPN and the RPN of a model of any architecture of this
    # project (pre-training, as the paper starts from MS COCO weights); every other part stays random
    init_modules: tuple = ()

    def to_dict(self) -> dict:
        d = asdict(self)
        d["model"] = self.model.to_dict()
        for k in ("lr_steps", "scale_jitter", "mix_weights", "init_modules"):
            d[k] = list(getattr(self, k))
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        _reject_unknown_fields(cls, d, "training")
        _check_field_types(cls, d, "training")
        kw = dict(d)
        kw["model"] = ModelConfig.from_dict(kw.get("model", {}))
        for k in ("lr_steps", "scale_jitter", "mix_weights", "init_modules"):
            if k in kw:
                kw[k] = tuple(kw[k])
        return cls(**kw)
