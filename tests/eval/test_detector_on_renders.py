"""The shipped native-scale detector on rendered fruit of known size: the automatic working scale
brings the fruit to the size the model was trained for at any resolution, and tiled inference
agrees with whole-image inference."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from detector.inference import DEFAULT_WEIGHTS, EllipseDetector
from eval.fruit_scenes import RenderOptions, _scene_rng, _setting_scene, render_view
from quadric_slam.camera import Camera
from quadric_slam.iou import ellipse_iou_matrix

pytestmark = pytest.mark.skipif(not DEFAULT_WEIGHTS.is_file(), reason="shipped weights not present")


@pytest.fixture(scope="module")
def detector() -> EllipseDetector:
    torch.set_num_threads(1)
    det = EllipseDetector.load(None, "cpu")
    assert det.native_scale, "the shipped model is a native-scale model"
    return det


def _render(size: int, index: int = 0, view: int = 0):
    opts = RenderOptions(image_size=size)
    cluster, K, poses = _setting_scene(0, index, 3, opts)
    rgb, _ids, ellipses = render_view(cluster, Camera(K, size, size, poses[view]), _scene_rng(0, "3d", index, 1 + view))
    return rgb, ellipses


@pytest.mark.parametrize("size", [128, 512])
def test_automatic_scale_brings_the_fruit_to_the_trained_size(detector, size):
    rgb, ellipses = _render(size)
    median_diameter = float(np.median(2 * np.sqrt(ellipses[:, 2] * ellipses[:, 3])))
    out = detector.predict([rgb])[0]
    at_scale = out["scale"] * median_diameter
    fruit_px = detector.config.fruit_px
    assert fruit_px / 1.5 <= at_scale <= fruit_px * 1.5, (size, out["scale"], median_diameter)
    # and it finds the fruit: most of the objects' ellipses are matched
    iou = ellipse_iou_matrix(out["ellipses"][out["scores"] >= 0.5], ellipses)
    assert (iou.max(axis=0) >= 0.5).mean() >= 0.5 if iou.size else False


def test_scale_follows_the_resolution(detector):
    s128 = detector.predict([_render(128)[0]])[0]["scale"]
    s512 = detector.predict([_render(512)[0]])[0]["scale"]
    assert 4 / 1.5 <= s128 / s512 <= 4 * 1.5


def test_tiles_agree_with_the_whole_image(detector):
    rgb, _ = _render(256, index=3)
    whole = detector.predict([rgb], scale=0.75)[0]
    tiled_det = EllipseDetector(detector.model, dataclasses.replace(detector.config, tile_size=128, tile_overlap=64),
                                detector.device)
    tiled = tiled_det.predict([rgb], scale=0.75)[0]
    a = whole["ellipses"][whole["scores"] >= 0.5]
    b = tiled["ellipses"][tiled["scores"] >= 0.5]
    assert len(a) >= 3
    assert abs(len(a) - len(b)) <= max(1, len(a) // 5)
    iou = ellipse_iou_matrix(a, b)
    assert (iou.max(axis=1) >= 0.7).mean() >= 0.8  # the same fruit, the same ellipses
