"""COCO+ellipse reader: parsing, targets, augmentation through the dataset, and errors naming file/entry/field."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from detector.augment import AugmentParams, boxes_from_masks
from detector.dataset import EllipseDetectionDataset, read_ellipse_coco
from quadric_slam.errors import InputError
from tests.detector.tiny_coco import write_tiny_coco


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return write_tiny_coco(tmp_path_factory.mktemp("coco"), 4, seed=3, objects=(2, 2), empty_images=1)


def test_reads_records_boxes_ellipses_and_masks(tiny):
    recs = read_ellipse_coco(tiny)
    data = json.loads(tiny.read_text())
    assert len(recs) == 5 and len(recs[-1].ellipses) == 0  # the image without annotations is kept
    assert sum(len(r.ellipses) for r in recs) == len(data["annotations"])
    ann = data["annotations"][0]
    r0 = recs[0]
    x, y, w, h = ann["bbox"]
    np.testing.assert_allclose(r0.boxes[0], [x, y, x + w, y + h])
    np.testing.assert_allclose(r0.ellipses[0], ann["ellipse"])
    masks = r0.decode_masks()
    assert masks.shape == (len(r0.ellipses), 128, 128)
    # the RLE's box in our convention is the annotated visible box
    np.testing.assert_allclose(boxes_from_masks(masks), r0.boxes)


def test_dataset_gives_model_inputs(tiny):
    ds = EllipseDetectionDataset(tiny, 128)
    img, tgt = ds[0]
    assert img.shape == (3, 128, 128) and img.dtype == torch.float32 and 0 <= img.min() and img.max() <= 1
    assert tgt["boxes"].shape == (len(ds.records[0].ellipses), 4) and tgt["labels"].dtype == torch.int64
    assert torch.all(tgt["labels"] == 1)
    np.testing.assert_allclose(tgt["ellipses"].numpy(), ds.records[0].ellipses, atol=1e-4)
    img4, tgt4 = ds[4]
    assert tgt4["boxes"].shape == (0, 4) and tgt4["ellipses"].shape == (0, 5)


def test_resize_to_model_size_scales_annotations(tiny):
    ds = EllipseDetectionDataset(tiny, 64)
    img, tgt = ds[0]
    assert img.shape == (3, 64, 64)
    e = ds.records[0].ellipses[0]
    # u' = (u + 0.5) / 2 - 0.5
    np.testing.assert_allclose(tgt["ellipses"][0, :2].numpy(), (e[:2] + 0.5) / 2 - 0.5, atol=1e-4)
    np.testing.assert_allclose(tgt["ellipses"][0, 2:4].numpy(), e[2:4] / 2, atol=1e-4)


def test_augmented_samples_are_seeded_by_epoch_and_index(tiny):
    ds = EllipseDetectionDataset(tiny, 128, AugmentParams(rotation_prob=1.0), seed=5)
    a1, t1 = ds.sample(1, epoch=2)
    a2, t2 = ds.sample(1, epoch=2)
    a3, _ = ds.sample(1, epoch=3)
    assert torch.equal(a1, a2) and torch.equal(t1["ellipses"], t2["ellipses"])
    assert not torch.equal(a1, a3)


def _write(tmp_path, data):
    p = tmp_path / "annotations.json"
    p.write_text(json.dumps(data))
    return p


def _base(tiny):
    return json.loads(tiny.read_text())


@pytest.mark.parametrize("mutate, match", [
    (lambda d: d.pop("images"), r"images: missing or not a list"),
    (lambda d: d["images"][1].pop("width"), r"images\[1\]\.width: missing"),
    (lambda d: d["images"][0].update(file_name="../x.png"), r"images\[0\]\.file_name"),
    (lambda d: d["images"][0].update(file_name="images/nope.png"), r"images\[0\]\.file_name: image file not found"),
    (lambda d: d["images"].append(dict(d["images"][0])), r"images\[5\]\.id: duplicate"),
    (lambda d: d["annotations"][2].update(bbox=[1, 2, 3]), r"annotations\[2\]\.bbox: expected a list of 4"),
    (lambda d: d["annotations"][2].update(bbox=[1, 2, 0, 3]), r"annotations\[2\]\.bbox: width and height"),
    (lambda d: d["annotations"][1].update(ellipse=[1, 2, -3, 4, 0]),
     r"annotations\[1\]\.ellipse\[2\]: semi-axis must be > 0"),
    (lambda d: d["annotations"][1].update(ellipse=[1, 2, "a", 4, 0]), r"annotations\[1\]\.ellipse\[2\]"),
    (lambda d: d["annotations"][0].pop("ellipse"), r"annotations\[0\]\.ellipse: missing"),
    (lambda d: d["annotations"][0].update(image_id=999), r"annotations\[0\]\.image_id: unknown image id 999"),
    (lambda d: d["annotations"][0].update(visibility=1.5), r"annotations\[0\]\.visibility"),
    (lambda d: d["annotations"][0]["segmentation"].update(size=[64, 64]), r"annotations\[0\]\.segmentation\.size"),
])
def test_errors_name_file_entry_and_field(tiny, tmp_path, mutate, match):
    data = _base(tiny)
    mutate(data)
    (tmp_path / "images").symlink_to(tiny.parent / "images")
    p = _write(tmp_path, data)
    with pytest.raises(InputError, match=match) as info:
        read_ellipse_coco(p)
    assert str(p) in str(info.value)


def test_missing_and_invalid_files(tmp_path):
    with pytest.raises(InputError, match="no such annotations file"):
        read_ellipse_coco(tmp_path / "none.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        read_ellipse_coco(bad)


def test_unreadable_image_and_size_mismatch(tiny, tmp_path):
    data = _base(tiny)
    (tmp_path / "images").mkdir()
    (tmp_path / "images" / "img_000.png").write_bytes(b"not a png")
    data["images"] = data["images"][:1]
    data["annotations"] = [a for a in data["annotations"] if a["image_id"] == 1]
    ds = EllipseDetectionDataset(_write(tmp_path, data), 128)
    with pytest.raises(InputError, match="cannot be decoded as an image"):
        ds[0]
    import shutil

    shutil.copy(tiny.parent / "images" / "img_000.png", tmp_path / "images" / "img_000.png")
    data["images"][0]["width"] = 100
    data["annotations"] = []
    ds = EllipseDetectionDataset(_write(tmp_path, data), 128)
    with pytest.raises(InputError, match=r"images\[0\]\.width/height: .*128x128, the file says 100x128"):
        ds[0]
