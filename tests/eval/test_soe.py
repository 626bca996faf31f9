"""SOE generator: exact annotations, visibility in range, determinism."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from pycocotools import mask as mask_utils

from eval import soe
from eval.coco_io import object_annotations
from quadric_slam.iou import rasterize_ellipse


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_masks_without_occluders_are_the_rasterised_annotations(seed):
    rng = np.random.default_rng(seed)
    layout = soe.sample_soe_layout(rng)
    _, ids = soe.render_soe(layout, rng, occluders=False)
    above = np.zeros(ids.shape, bool)
    for i in range(len(layout.ellipses) - 1, -1, -1):  # from the top of the drawing order down
        whole = rasterize_ellipse(layout.ellipses[i], soe.IMAGE_SIZE, soe.IMAGE_SIZE)
        assert np.array_equal(ids == i, whole & ~above)
        above |= whole
    # the topmost ellipse is fully visible: its mask is exactly rasterize_ellipse of its annotation
    top = len(layout.ellipses) - 1
    anns = object_annotations(ids, layout.ellipses)
    top_ann = next(a for a in anns if a["object_id"] == top)
    assert np.array_equal(mask_utils.decode(top_ann["segmentation"]).astype(bool),
                          rasterize_ellipse(np.array(top_ann["ellipse"]), soe.IMAGE_SIZE, soe.IMAGE_SIZE))
    assert top_ann["visibility"] == 1.0


@pytest.mark.parametrize("seed", [3, 4, 5, 6])
def test_visibility_in_range_and_annotations_agree(seed):
    rng = np.random.default_rng(seed)
    layout = soe.sample_soe_layout(rng)
    rgb, ids = soe.render_soe(layout, rng)
    assert rgb.shape == (128, 128, 3) and rgb.dtype == np.uint8
    anns = object_annotations(ids, layout.ellipses)
    assert len(anns) == len(layout.ellipses) >= 1  # every drawn ellipse is annotated
    for ann in anns:
        lo, hi = soe.VISIBILITY_RANGE
        assert lo <= ann["visibility"] <= hi
        mask = mask_utils.decode(ann["segmentation"]).astype(bool)
        assert np.array_equal(mask, ids == ann["object_id"])
        whole = rasterize_ellipse(np.array(ann["ellipse"]), 128, 128)
        assert not np.any(mask & ~whole)  # visible part lies within the whole ellipse
        assert ann["visibility"] == pytest.approx(mask.sum() / whole.sum())
        assert ann["area"] == mask.sum()
        vs, us = np.nonzero(mask)
        assert ann["bbox"] == [us.min() - 0.5, vs.min() - 0.5, us.max() - us.min() + 1, vs.max() - vs.min() + 1]
        e = ann["ellipse"]
        assert 12 - 1e-9 <= e[2] <= 24 + 1e-9 and 0.45 - 1e-9 <= e[3] / e[2] <= 1.0
        assert -np.pi / 2 < e[4] <= np.pi / 2


def test_triangle_masks_use_pixel_centers():
    tri = np.array([[[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]]])
    m = soe.triangle_masks(tri, 16)[0]
    u, v = np.meshgrid(np.arange(16), np.arange(16))
    assert np.array_equal(m, (u >= 0) & (v >= 0) & (u + v <= 10))


def _tree_bytes(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_generate_soe_is_deterministic(tmp_path):
    args = ["--train", "6", "--test", "3", "--val", "2", "--seed", "5"]
    assert soe.main(["--out", str(tmp_path / "a"), *args, "--workers", "1"]) == 0
    assert soe.main(["--out", str(tmp_path / "b"), *args, "--workers", "2"]) == 0
    a, b = _tree_bytes(tmp_path / "a"), _tree_bytes(tmp_path / "b")
    assert a == b
    assert sorted(a) == sorted(["train/annotations.json", "test/annotations.json", "val/annotations.json"]
                               + [f"train/images/{i:06d}.png" for i in range(6)]
                               + [f"test/images/{i:06d}.png" for i in range(3)]
                               + [f"val/images/{i:06d}.png" for i in range(2)])
    # the validation split is its own draw, not a copy of the test split
    assert a["val/images/000000.png"] != a["test/images/000000.png"]
    train = json.loads(a["train/annotations.json"])
    assert len(train["images"]) == 6 and train["categories"][0]["id"] == 1
    assert all(0.3 <= x["visibility"] <= 0.6 and x["iscrowd"] == 0 for x in train["annotations"])
    # another seed gives other images
    assert soe.main(["--out", str(tmp_path / "c"), "--train", "1", "--test", "0", "--val", "0", "--seed", "6"]) == 0
    assert (tmp_path / "c/train/images/000000.png").read_bytes() != a["train/images/000000.png"]


def test_contact_sheet_draws_the_ground_truth(tmp_path):
    from eval import contact_sheet

    assert soe.main(["--out", str(tmp_path), "--train", "0", "--test", "5", "--val", "0", "--seed", "1"]) == 0
    out = tmp_path / "sheet.png"
    assert contact_sheet.main(["--set", str(tmp_path / "test/annotations.json"), "--out", str(out), "--n", "4",
                               "--cols", "2"]) == 0
    sheet = contact_sheet.contact_sheet(tmp_path / "test/annotations.json", n=4, cols=2, scale=3)
    assert sheet.shape == (2 * (384 + 4) + 4, 2 * (384 + 4) + 4, 3)
    yellow = np.all(np.abs(sheet.astype(int) - contact_sheet.ELLIPSE_COLOR) < 40, axis=-1)
    cyan = np.all(np.abs(sheet.astype(int) - contact_sheet.BOX_COLOR) < 40, axis=-1)
    assert yellow.sum() > 200 and cyan.sum() > 200
    assert contact_sheet.main(["--set", str(tmp_path / "missing.json"), "--out", str(out)]) == 2


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_separated_layout_has_disjoint_whole_ellipses_and_no_occluders(seed):
    from eval.coco_io import rasterized_ellipse_masks
    from eval.soe import sample_separated_layout

    layout = sample_separated_layout(np.random.default_rng(seed))
    assert 1 <= len(layout.ellipses) <= 4 and len(layout.triangles) == 0
    masks = rasterized_ellipse_masks(layout.ellipses, layout.size, layout.size)
    assert masks.sum(axis=0).max() == 1
    rgb, ids = soe.render_soe(layout, np.random.default_rng(seed))
    for i, m in enumerate(masks):
        assert np.array_equal(ids == i, m)  # every ellipse wholly visible (r_o = 1)
