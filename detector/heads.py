"""Heads of Ellipse R-CNN (Sec. IV-C, IV-D, Fig. 8): feature-region refinement (box head), the
U-Net occlusion-pattern head, the ellipse regressor MLP (f_e and the six offsets, plus the
Laplace scales), visible-part attention (w_r, f_o = w_r * f_r -> f_c), the DeepParts+ variant
and the classifier on ``[f_c, f_e]``.

Fig. 8 is missing from the paper source; what the text implies, with our sizes chosen for the
CPU budget: BatchNorm + ReLU after every layer except the outputs; the U-Net takes the refined
14x14 features and joins the refined 7x7 features at its 7x7 level; its 3x3 bottleneck is the
latent f_l; the decoder predicts the visible-ellipse shape at 14x14.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torchvision.models.detection.faster_rcnn import TwoMLPHead

from .config import ModelConfig


def conv_bn_relu(cin: int, cout: int, k: int = 3) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, padding=k // 2, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


def linear_bn_relu(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(cin, cout, bias=False), nn.BatchNorm1d(cout), nn.ReLU(inplace=True))


class RefinementBoxHead(nn.Module):
    """Feature-region refinement (Sec. IV-C): TwoMLPHead over the proposal's 7x7 RoI and a
    class-specific box-delta output (torchvision's box coder), giving the refined visible box."""

    def __init__(self, in_channels: int, roi_size: int, representation_size: int, num_classes: int):
        super().__init__()
        self.mlp = TwoMLPHead(in_channels * roi_size * roi_size, representation_size)
        self.bbox_pred = nn.Linear(representation_size, num_classes * 4)

    def forward(self, x: Tensor) -> Tensor:
        return self.bbox_pred(self.mlp(x))


class OcclusionUNet(nn.Module):
    """U-Net over the refined features (Sec. IV-D), lean for the CPU budget.

    1x1 reductions of the 14x14 and 7x7 RoIs; encoder 14x14 -> 7x7 (joined by the reduced 7x7
    RoI) -> 3x3 bottleneck = the latent f_l; decoder (when ``with_decoder``) with skip
    connections back to a 14x14 logit map of the visible ellipse shape in Q. Without the decoder
    it is the plain encoder used by the ablations without the occlusion head (same regressor
    capacity, no L_occl).
    """

    def __init__(self, in_channels: int, with_decoder: bool, c1: int = 16, c2: int = 32, c3: int = 32):
        super().__init__()
        self.reduce14 = conv_bn_relu(in_channels, c1, k=1)
        self.reduce7 = conv_bn_relu(in_channels, c1, k=1)
        self.enc1 = conv_bn_relu(c1, c1)  # 14x14
        self.enc2 = conv_bn_relu(2 * c1, c2)  # 7x7
        self.bottleneck = conv_bn_relu(c2, c3)  # 3x3
        self.with_decoder = with_decoder
        self.latent_dim = c3 * 9
        if with_decoder:
            self.dec2 = conv_bn_relu(c3 + c2, c1)  # 7x7
            self.dec1 = conv_bn_relu(c1 + c1, c1 // 2)  # 14x14
            self.mask_logits = nn.Conv2d(c1 // 2, 1, 1)

    def forward(self, f14: Tensor, f7: Tensor) -> tuple[Tensor, Tensor | None]:
        e1 = self.enc1(self.reduce14(f14))
        e2 = self.enc2(torch.cat([F.max_pool2d(e1, 2), self.reduce7(f7)], dim=1))
        z = self.bottleneck(F.max_pool2d(e2, 2))
        latent = z.flatten(1)
        if not self.with_decoder:
            return latent, None
        d2 = self.dec2(torch.cat([F.interpolate(z, size=e2.shape[-2:], mode="nearest"), e2], dim=1))
        d1 = self.dec1(torch.cat([F.interpolate(d2, size=e1.shape[-2:], mode="nearest"), e1], dim=1))
        return latent, self.mask_logits(d1)[:, 0]


class DeepPartsScorer(nn.Module):
    """DeepParts+ (ablation): ``P`` learned occlusion patterns (soft masks over the 7x7 region);
    each pattern pools the region features into a part feature scored by its own linear part
    detector; an MLP over the ``P`` part scores gives f_c."""

    def __init__(self, channels: int, size: int, patterns: int, out_dim: int):
        super().__init__()
        self.pattern_logits = nn.Parameter(torch.randn(patterns, size, size) * 0.5)
        self.part_weight = nn.Parameter(torch.randn(patterns, channels) * channels ** -0.5)
        self.part_bias = nn.Parameter(torch.zeros(patterns))
        self.mlp = nn.Sequential(linear_bn_relu(patterns, out_dim), linear_bn_relu(out_dim, out_dim))

    def forward(self, f: Tensor) -> Tensor:
        w = torch.sigmoid(self.pattern_logits)
        w = w / w.sum(dim=(1, 2), keepdim=True)
        parts = torch.einsum("nchw,phw->npc", f, w)
        scores = (parts * self.part_weight).sum(-1) + self.part_bias
        return self.mlp(scores)


class EllipseHead(nn.Module):
    """The ellipse stage on the refined (zero-padded) RoIs over Q.

    forward(f14, f7) -> dict with ``class_logits`` (N, num_classes), ``offsets`` (N, 6) (Eq. 7
    order dx, dy, da, db, ds, dTheta), ``laplace_scales`` (N, 6) when ``predict_sigma``,
    ``angle_vector`` (N, 2) (cos 2Theta, sin 2Theta) when ``angle_vector_head`` and
    ``mask_logits`` (N, 14, 14) when ``occlusion_head``. f_r is the refined 7x7 feature map.
    """

    def __init__(self, channels: int, representation_size: int, roi_size: int, num_classes: int, *,
                 occlusion_head: bool, attention: bool, concat_ellipse_features: bool, deepparts_patterns: int,
                 predict_sigma: bool, angle_vector_head: bool = False):
        """``channels``: FPN channels C of f_r; ``representation_size``: width of f_e and f_c;
        ``roi_size``: side of the small (7x7) RoI f_r; the switches as :class:`detector.config.ModelConfig`."""
        super().__init__()
        self.occlusion_head = bool(occlusion_head)
        self.concat_ellipse_features = bool(concat_ellipse_features)
        rep = representation_size
        size7 = roi_size
        self.unet = OcclusionUNet(channels, with_decoder=occlusion_head)
        latent = self.unet.latent_dim
        # ellipse regressor: f_l -> f_e -> offsets
        self.ellipse_mlp = nn.Sequential(linear_bn_relu(latent, rep), linear_bn_relu(rep, rep))
        self.offsets = nn.Linear(rep, 6)
        self.log_scales = nn.Linear(rep, 6) if predict_sigma else None
        # the doubled-angle vector v = (cos 2Theta, sin 2Theta) from f_e (beyond the paper)
        self.angle_vector = nn.Linear(rep, 2) if angle_vector_head else None
        # visible-part attention w_r: from f_l (learned partial visibility) with the occlusion
        # head, from the squeezed f_r (SENet+) without it
        if attention:
            att_in = latent if occlusion_head else channels
            self.attention = nn.Sequential(linear_bn_relu(att_in, max(channels // 4, 8)),
                                           nn.Linear(max(channels // 4, 8), channels))
        else:
            self.attention = None
        if deepparts_patterns > 0:
            self.fc_head = DeepPartsScorer(channels, size7, deepparts_patterns, rep)
        else:
            # f_o -> f_c: a 1x1 channel reduction, then an MLP layer
            self.fc_head = nn.Sequential(conv_bn_relu(channels, 16, k=1), nn.Flatten(1),
                                         linear_bn_relu(16 * size7 * size7, rep))
        cls_in = 2 * rep if concat_ellipse_features else rep
        self.cls_score = nn.Linear(cls_in, num_classes)
        nn.init.normal_(self.offsets.weight, std=0.001)
        nn.init.zeros_(self.offsets.bias)
        if self.log_scales is not None:
            nn.init.normal_(self.log_scales.weight, std=0.001)
            nn.init.constant_(self.log_scales.bias, -2.0)

    @classmethod
    def from_config(cls, config: ModelConfig, channels: int) -> "EllipseHead":
        """The head that ``config`` describes, over FPN features of ``channels`` channels."""
        return cls(channels, config.representation_size, config.ellipse_roi_sizes[1], config.num_classes,
                   occlusion_head=config.occlusion_head, attention=config.attention,
                   concat_ellipse_features=config.concat_ellipse_features,
                   deepparts_patterns=config.deepparts_patterns, predict_sigma=config.predict_sigma,
                   angle_vector_head=config.angle_vector_head)

    def forward(self, f14: Tensor, f7: Tensor) -> dict[str, Tensor]:
        latent, mask_logits = self.unet(f14, f7)
        f_e = self.ellipse_mlp(latent)
        out = {"offsets": self.offsets(f_e)}
        if self.log_scales is not None:
            out["laplace_scales"] = torch.exp(self.log_scales(f_e).clamp(-8.0, 5.0))
        if self.angle_vector is not None:
            out["angle_vector"] = self.angle_vector(f_e)
        if mask_logits is not None:
            out["mask_logits"] = mask_logits
        f_r = f7
        if self.attention is not None:
            att_in = latent if self.occlusion_head else f_r.mean(dim=(2, 3))
            w_r = torch.sigmoid(self.attention(att_in))
            f_o = w_r[:, :, None, None] * f_r  # channel-wise re-weighting
        else:
            f_o = f_r
        f_c = self.fc_head(f_o)
        cls_in = torch.cat([f_c, f_e], dim=1) if self.concat_ellipse_features else f_c
        out["class_logits"] = self.cls_score(cls_in)
        return out


class RescoringHead(nn.Module):
    """Second-stage re-scorer of final detections (beyond the paper; :mod:`detector.rescoring`).

    Input: the ellipse stage's two RoIs over the (zero-padded) square Q of each detection, the 7x7
    f_r and the 14x14 map average-pooled to 7x7, stacked to ``(N, 2C, 7, 7)`` (:meth:`inputs`).
    Two 3x3 conv layers and an MLP give a logit correction ``delta`` (N,), added to the
    classifier's calibrated logit. The output layer starts at zero, so an unfitted head leaves
    every score as it was.
    """

    def __init__(self, channels: int, width: int = 32, hidden: int = 128, roi_size: int = 7):
        super().__init__()
        self.net = nn.Sequential(conv_bn_relu(2 * channels, width), conv_bn_relu(width, width), nn.Flatten(1),
                                 linear_bn_relu(width * roi_size * roi_size, hidden), nn.Dropout(0.3))
        self.delta = nn.Linear(hidden, 1)
        nn.init.zeros_(self.delta.weight)
        nn.init.zeros_(self.delta.bias)

    @staticmethod
    def inputs(f14: Tensor, f7: Tensor) -> Tensor:
        """``(N, 2C, 7, 7)``: f_r beside the 14x14 RoI average-pooled to its size."""
        return torch.cat([f7, F.adaptive_avg_pool2d(f14, f7.shape[-2:])], dim=1)

    def forward(self, x: Tensor) -> Tensor:
        return self.delta(self.net(x))[:, 0]


class EllipseRefinerHead(nn.Module):
    """Second-stage refinement of the final ellipses (beyond the paper; :mod:`detector.ellipse_refinement`).

    Input: the same two RoIs as :class:`RescoringHead` (``(N, 2C, 7, 7)``, :meth:`RescoringHead.inputs`)
    and each detection's ellipse expressed in its square Q (``(N, 6)``,
    :func:`detector.ellipse_refinement.ellipse_code`). Two 3x3 conv layers and an MLP over the features,
    joined by the code, give five corrections (N, 5): the centre shift in units of Q_l, the log
    factors of the two semi-axes and the turn of the axes (each in the units of
    ``ellipse_refinement.CORRECTION_SCALES``). The
    output layer starts at zero, so an unfitted head leaves every ellipse as it was.
    """

    def __init__(self, channels: int, width: int = 32, hidden: int = 128, roi_size: int = 7, code_dim: int = 6):
        super().__init__()
        self.net = nn.Sequential(conv_bn_relu(2 * channels, width), conv_bn_relu(width, width), nn.Flatten(1),
                                 linear_bn_relu(width * roi_size * roi_size, hidden))
        self.joint = linear_bn_relu(hidden + code_dim, hidden)
        self.corrections = nn.Linear(hidden, 5)
        nn.init.zeros_(self.corrections.weight)
        nn.init.zeros_(self.corrections.bias)

    def forward(self, x: Tensor, code: Tensor) -> Tensor:
        return self.corrections(self.joint(torch.cat([self.net(x), code.to(x.dtype)], dim=1)))


def strided_conv_bn_relu(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


class PixelRefinerHead(nn.Module):
    """Refinement of the final ellipses from the input image's pixels (beyond the paper;
    :mod:`detector.pixel_refinement`).

    Input: an RGB crop of the input image around each detection (``(N, 3, 96, 96)`` in [0, 1],
    :func:`detector.pixel_refinement.extract_crops`) and the detection's own shape (``(N, 4)``,
    :func:`detector.pixel_refinement.crop_code`). Six conv layers (four of stride 2: 96 -> 6 px) and an
    MLP over the crop, joined by the code, give six corrections (the centre shift, the log factors of
    the two semi-axes and the shift of the doubled-angle vector, in the units of
    ``pixel_refinement.CORRECTION_SCALES``). The output layer starts at zero, so an unfitted head
    leaves every ellipse as it was.
    """

    def __init__(self, width: int = 32, hidden: int = 128, crop_px: int = 96, code_dim: int = 4):
        super().__init__()
        w = width
        self.net = nn.Sequential(strided_conv_bn_relu(3, w // 2), strided_conv_bn_relu(w // 2, w), conv_bn_relu(w, w),
                                 strided_conv_bn_relu(w, 2 * w), conv_bn_relu(2 * w, 2 * w),
                                 strided_conv_bn_relu(2 * w, 2 * w), nn.Flatten(1),
                                 linear_bn_relu(2 * w * (crop_px // 16) ** 2, hidden))
        self.joint = linear_bn_relu(hidden + code_dim, hidden)
        self.corrections = nn.Linear(hidden, 6)
        nn.init.zeros_(self.corrections.weight)
        nn.init.zeros_(self.corrections.bias)

    def forward(self, crops: Tensor, code: Tensor) -> Tensor:
        return self.corrections(self.joint(torch.cat([self.net(crops), code.to(crops.dtype)], dim=1)))
