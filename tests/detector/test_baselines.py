"""Mask R-CNN+ / Mask R-CNN* baselines: target conversion, training and eval forward, dispatcher."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from detector.baselines import (
    ARCHITECTURES,
    MaskRCNNEllipseBaseline,
    boxes_pixel_mask,
    build_detector,
    clip_boxes_to_extent,
    ellipse_bboxes,
    paste_masks_pixel_centers,
    rasterize_ellipses,
    visible_part_targets,
    whole_object_targets,
)
from detector.config import ModelConfig
from detector.model import EllipseRCNN
from quadric_slam.ellipse import ellipse_bbox
from detector.mvee import masks_to_ellipses
from quadric_slam.iou import ellipse_iou, rasterize_ellipse

ELLIPSES = torch.tensor([[30.0, 25.0, 25.0, 15.0, 0.3], [100.0, 100.0, 40.0, 20.0, -0.5], [64.0, 5.0, 6.0, 6.0, 0.0]])


def _small_config(arch: str) -> ModelConfig:
    return ModelConfig(architecture=arch, rpn_pre_nms_top_n_train=100, rpn_post_nms_top_n_train=50,
                       rpn_pre_nms_top_n_test=60, rpn_post_nms_top_n_test=30, rpn_batch_size_per_image=32,
                       box_batch_size_per_image=32, representation_size=64, detections_per_img=10)


def _targets(scale: float = 1.0):
    """Targets of a 128 x 128 image (image 0) and an empty one (image 1), scaled by ``scale``."""
    visible = torch.tensor([[5.0, 10.0, 50.0, 40.0], [70.0, 70.0, 127.5, 127.5], [58.0, -0.5, 70.0, 11.0]]) * scale
    ellipses = ELLIPSES * torch.tensor([scale, scale, scale, scale, 1.0])
    t0 = {"boxes": visible, "labels": torch.ones(3, dtype=torch.int64), "ellipses": ellipses}
    t1 = {"boxes": torch.zeros(0, 4), "labels": torch.zeros(0, dtype=torch.int64), "ellipses": torch.zeros(0, 5)}
    return t0, t1


def test_torch_geometry_matches_the_numpy_core():
    np.testing.assert_allclose(ellipse_bboxes(ELLIPSES.double()).numpy(), ellipse_bbox(ELLIPSES.double().numpy()),
                               atol=1e-9)
    masks = rasterize_ellipses(ELLIPSES, 128, 96).numpy()
    for m, e in zip(masks, ELLIPSES.double().numpy()):
        ref = rasterize_ellipse(e, 128, 96)
        assert m.shape == ref.shape == (96, 128)
        assert (m != ref).sum() <= 2  # float32 vs float64 on pixels lying on the boundary
        assert ref.sum() > 0
    clipped = clip_boxes_to_extent(torch.tensor([[-10.0, -3.0, 200.0, 50.0]]), 128, 96)
    np.testing.assert_allclose(clipped.numpy(), [[-0.5, -0.5, 127.5, 50.0]])
    inside = boxes_pixel_mask(torch.tensor([[1.5, 0.0, 3.0, 1.2]]), 6, 4)[0].numpy()
    assert inside.sum() == 4 and inside[0, 2] and inside[1, 3] and not inside[0, 1] and not inside[2, 2]


def test_whole_object_targets_are_clipped_ellipse_boxes_and_masks():
    t0, _ = _targets()
    out = whole_object_targets(t0, 128, 128)
    assert out["boxes"].shape == (3, 4) and out["masks"].shape == (3, 128, 128)
    expected = np.clip(ellipse_bbox(ELLIPSES.double().numpy()), -0.5, 127.5)
    np.testing.assert_allclose(out["boxes"].numpy(), expected, atol=1e-4)
    # the whole mask reaches beyond the visible box of object 0 (occluded part)
    assert out["masks"][0].sum() > visible_part_targets(t0, 128, 128)["masks"][0].sum()
    # an ellipse entirely outside the image is dropped
    far = {"boxes": torch.tensor([[0.0, 0.0, 1.0, 1.0]]), "labels": torch.ones(1, dtype=torch.int64),
           "ellipses": torch.tensor([[-50.0, -50.0, 5.0, 3.0, 0.0]])}
    assert whole_object_targets(far, 128, 128)["boxes"].shape == (0, 4)


def test_visible_targets_use_given_masks_or_cut_the_ellipse_to_the_box():
    t0, _ = _targets()
    out = visible_part_targets(t0, 128, 128)
    torch.testing.assert_close(out["boxes"], t0["boxes"])
    m = out["masks"][0].bool()
    v, u = torch.nonzero(m, as_tuple=True)
    assert u.min() >= 5 and u.max() <= 50 and v.min() >= 10 and v.max() <= 40
    given = dict(t0, masks=torch.zeros(3, 128, 128, dtype=torch.bool))
    given["masks"][1, 80:90, 80:90] = True
    assert visible_part_targets(given, 128, 128)["masks"][1].sum() == 100
    with pytest.raises(ValueError):
        visible_part_targets(dict(t0, masks=torch.zeros(3, 64, 64, dtype=torch.bool)), 128, 128)


@pytest.mark.parametrize("arch", ["mask_rcnn_plus", "mask_rcnn_visible"])
def test_train_and_eval_forward(arch):
    torch.manual_seed(0)
    model = build_detector(_small_config(arch))
    assert isinstance(model, MaskRCNNEllipseBaseline)
    assert model.regions == ("whole" if arch == "mask_rcnn_plus" else "visible")
    images = [torch.rand(3, 64, 64), torch.rand(3, 48, 64)]
    model.train()
    losses = model(images, list(_targets(0.5)))
    assert set(losses) == {"loss_classifier", "loss_box_reg", "loss_mask", "loss_objectness", "loss_rpn_box_reg"}
    assert all(torch.isfinite(v) for v in losses.values())
    total = sum(losses.values())
    total.backward()
    grads = [p.grad for p in model.parameters() if p.requires_grad]
    assert any(g is not None and float(g.abs().sum()) > 0 for g in grads)
    model.eval()
    with torch.no_grad():
        out = model(images)
    assert len(out) == 2
    for det, img in zip(out, images):
        n = det["boxes"].shape[0]
        assert n <= 10
        assert det["ellipses"].shape == (n, 5) and det["ellipses"].dtype == torch.float32
        assert det["scores"].shape == (n,) and det["labels"].shape == (n,)
        assert det["masks"].shape == (n, 1) + tuple(img.shape[-2:])
        e = det["ellipses"]
        assert torch.all(e[:, 2] >= e[:, 3]) and torch.all(e[:, 3] > 0)
        assert torch.all(e[:, 4] > -np.pi / 2 - 1e-6) and torch.all(e[:, 4] <= np.pi / 2 + 1e-6)


def test_ellipses_are_the_mvee_of_the_thresholded_masks():
    model = build_detector(_small_config("mask_rcnn_plus"))
    probs = torch.zeros(3, 1, 64, 80)
    truth = np.array([[30.0, 20.0, 12.0, 5.0, 0.4], [50.0, 40.0, 9.0, 9.0, 0.0]])
    for k, e in enumerate(truth):
        probs[k, 0] = torch.from_numpy(rasterize_ellipse(e, 80, 64)).float() * 0.9
    probs[2, 0] = 0.3  # below the threshold everywhere: no mask, no ellipse -> dropped
    det = {"boxes": torch.zeros(3, 4), "scores": torch.tensor([0.9, 0.8, 0.7]),
           "labels": torch.ones(3, dtype=torch.int64), "masks": probs}
    out = model.add_ellipses(det)
    assert out["ellipses"].shape == (2, 5) and out["scores"].tolist() == pytest.approx([0.9, 0.8])
    np.testing.assert_allclose(out["ellipses"][:, :4].numpy(), truth[:, :4], atol=0.6)


def test_pasting_inverts_the_mask_targets():
    """An ideal mask head (outputting exactly its training targets) gives back the ellipses, centred."""
    from torchvision.models.detection.roi_heads import paste_masks_in_image, project_masks_on_boxes

    rng = np.random.default_rng(0)
    n = 40
    a = rng.uniform(6, 35, n)
    truth = np.stack([rng.uniform(40, 88, n), rng.uniform(40, 88, n), a, rng.uniform(0.4, 1.0, n) * a,
                      rng.uniform(-1.5, 1.5, n)], axis=1)
    t = whole_object_targets({"ellipses": torch.tensor(truth, dtype=torch.float32), "boxes": torch.zeros(n, 4),
                              "labels": torch.ones(n, dtype=torch.int64)}, 128, 128)
    targets = project_masks_on_boxes(t["masks"], t["boxes"], torch.arange(n), 28)[:, None]
    ours = masks_to_ellipses((paste_masks_pixel_centers(targets, t["boxes"], (128, 128))[:, 0] >= 0.5).numpy())
    theirs = masks_to_ellipses((paste_masks_in_image(targets, t["boxes"], (128, 128))[:, 0] >= 0.5).numpy())
    assert np.abs(np.mean(ours[:, :2] - truth[:, :2], axis=0)).max() < 0.1
    assert ellipse_iou(ours, truth).mean() > 0.96
    # torchvision's paste (integer boxes, width x1 - x0 + 1) is off by half a pixel against its targets
    assert np.mean(theirs[:, :2] - truth[:, :2], axis=0).max() < -0.3
    assert ellipse_iou(theirs, truth).mean() < ellipse_iou(ours, truth).mean() - 0.02


def test_dispatcher():
    assert set(ARCHITECTURES) == {"ellipse_rcnn", "mask_rcnn_plus", "mask_rcnn_visible"}
    assert isinstance(build_detector(ModelConfig()), EllipseRCNN)
    with pytest.raises(ValueError, match="unknown architecture"):
        build_detector(ModelConfig(architecture="yolo"))
    cfg = ModelConfig(architecture="mask_rcnn_plus")
    assert ModelConfig.from_dict(cfg.to_dict()).architecture == "mask_rcnn_plus"


def test_backbone_is_the_ellipse_rcnn_one():
    cfg = _small_config("mask_rcnn_plus")
    ours = build_detector(cfg).mask_rcnn.backbone.state_dict()
    theirs = EllipseRCNN(ModelConfig(**{**cfg.__dict__, "architecture": "ellipse_rcnn"})).backbone.state_dict()
    assert {k: v.shape for k, v in ours.items()} == {k: v.shape for k, v in theirs.items()}


def test_training_needs_targets():
    model = build_detector(_small_config("mask_rcnn_plus")).train()
    with pytest.raises(ValueError):
        model([torch.rand(3, 32, 32)])
    with pytest.raises(ValueError, match="ellipses"):
        model([torch.rand(3, 32, 32)], [{"boxes": torch.zeros(0, 4), "labels": torch.zeros(0, dtype=torch.int64)}])
