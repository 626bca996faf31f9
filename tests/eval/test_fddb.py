"""FDDB reader, angle convention, COCO+ellipse conversion and the cross-validation seam."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from detector.augment import resize_affine, transform_ellipses
from detector.config import ModelConfig, TrainConfig
from detector.dataset import read_ellipse_coco
from eval.fddb import (
    convert_folds,
    cross_validate,
    cv_table,
    cv_table_markdown,
    ellipses_to_fddb,
    face_annotations,
    fddb_to_ellipses,
    find_image,
    format_ellipse_list,
    main,
    read_ellipse_list,
    read_fold,
    read_image_list,
)
from quadric_slam.ellipse import abs_angle_difference
from quadric_slam.errors import InputError
from quadric_slam.iou import mask_iou, rasterize_ellipse

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "fddb"
FOLDS_DIR = FIXTURE / "FDDB-folds"
PICS = FIXTURE / "originalPics"
FACE_BGR = np.array([60, 200, 40])


def test_reads_a_fold_in_our_convention():
    images = read_fold(FOLDS_DIR, 2)
    assert [im.name for im in images] == ["2002/07/19/big/img_131", "2002/07/20/big/img_12"]
    # "24.000000 14.500000 -1.350000 40.000000 50.000000  1" -> (cx, cy, a, b, theta)
    np.testing.assert_allclose(images[0].ellipses, [[40.0, 50.0, 24.0, 14.5, -1.35]])
    assert images[1].ellipses.shape == (2, 5)
    assert read_image_list(FOLDS_DIR / "FDDB-fold-02.txt") == [im.name for im in images]
    assert sum(len(read_fold(FOLDS_DIR, f)) for f in range(1, 11)) == 15


def test_conversion_normalises_and_round_trips(tmp_path):
    raw = np.array([[10.0, 20.0, 0.3, 5.0, 6.0],  # major < minor in the file: axes swap, angle + pi/2
                    [30.0, 12.0, 1.9, 7.0, 8.0]])  # angle beyond pi/2 wraps by pi
    e = fddb_to_ellipses(raw)
    np.testing.assert_allclose(e[0], [5.0, 6.0, 20.0, 10.0, 0.3 + np.pi / 2 - np.pi])
    np.testing.assert_allclose(e[1], [7.0, 8.0, 30.0, 12.0, 1.9 - np.pi])
    np.testing.assert_allclose(fddb_to_ellipses(ellipses_to_fddb(e)), e)
    images = read_ellipse_list(FOLDS_DIR / "FDDB-fold-06-ellipseList.txt")
    (tmp_path / "list.txt").write_text(format_ellipse_list(images))
    again = read_ellipse_list(tmp_path / "list.txt")
    assert [im.name for im in again] == [im.name for im in images]
    for a, b in zip(again, images):
        np.testing.assert_allclose(a.ellipses, b.ellipses, atol=1e-6)


def _face_pixels(name: str) -> np.ndarray:
    img = cv2.imread(str(PICS / f"{name}.jpg"), cv2.IMREAD_COLOR).astype(float)
    grey_face = cv2.cvtColor(FACE_BGR.astype(np.uint8)[None, None], cv2.COLOR_BGR2GRAY)[0, 0]
    if np.allclose(img[..., 0], img[..., 1], atol=2) and np.allclose(img[..., 1], img[..., 2], atol=2):
        return np.abs(img[..., 0] - grey_face) < 12
    return np.linalg.norm(img - FACE_BGR, axis=2) < 40


def test_angle_convention_matches_how_fddb_draws_its_ellipses():
    """Each face was drawn as FDDB's evaluation code draws the annotation; our ellipse must cover it."""
    checked_sign = 0
    for fold in range(1, 11):
        for im in read_fold(FOLDS_DIR, fold):
            drawn = _face_pixels(im.name)
            h, w = drawn.shape
            ours = np.zeros_like(drawn)
            mirrored = np.zeros_like(drawn)
            for e in im.ellipses:
                ours |= rasterize_ellipse(e, w, h)
                mirrored |= rasterize_ellipse(np.r_[e[:4], -e[4]], w, h)
            iou = mask_iou(ours, drawn)
            assert iou > 0.93, (im.name, iou)
            tilts = [np.degrees(abs_angle_difference(e[4], -e[4])) for e in im.ellipses]
            if min(tilts) > 20:  # mirroring the angle would change these faces visibly
                assert mask_iou(mirrored, drawn) < iou - 0.1, im.name
                checked_sign += 1
    assert checked_sign >= 8


@pytest.mark.parametrize("text, entry, field", [
    ("img_1\nx\n", "line 2", "number of faces"),
    ("img_1\n2\n10 5 0 3 3 1\n", "line 2", "number of faces"),
    ("img_1\n1\n10 5 0 3\n", "line 3", "face"),
    ("img_1\n1\n10 5 zero 3 3 1\n", "line 3", "angle"),
    ("img_1\n1\n10 -5 0 3 3 1\n", "line 3", "minor_axis_radius"),
    ("img_1\n1\n10 5 0 nan 3 1\n", "line 3", "center_x"),
    ("/abs/img\n0\n", "line 1", "image name"),
    ("img_1\n", "line 1", "number of faces"),
])
def test_bad_ellipse_lists_name_the_line_and_field(tmp_path, text, entry, field):
    p = tmp_path / "FDDB-fold-01-ellipseList.txt"
    p.write_text(text)
    with pytest.raises(InputError) as info:
        read_ellipse_list(p)
    assert info.value.entry == entry and info.value.field == field and str(p) in str(info.value)


def test_fold_lists_must_agree(tmp_path):
    shutil.copytree(FOLDS_DIR, tmp_path / "folds")
    lst = tmp_path / "folds" / "FDDB-fold-03.txt"
    lst.write_text(lst.read_text() + "2002/09/09/big/img_404\n")
    with pytest.raises(InputError, match="no faces listed"):
        read_fold(tmp_path / "folds", 3)
    with pytest.raises(InputError, match="no such file"):
        read_fold(tmp_path / "nowhere", 3)
    with pytest.raises(InputError, match="not found"):
        find_image(FIXTURE, "2002/01/01/big/missing")
    assert find_image(FIXTURE, "2002/07/19/big/img_130") == PICS / "2002/07/19/big/img_130.jpg"


def test_convert_folds_writes_readable_coco_sets(tmp_path):
    data = tmp_path / "data"
    sets = convert_folds(FIXTURE, FOLDS_DIR, data, image_size=64)
    assert sets.n_images == 15 and sets.n_faces == 17 and sets.n_faces_dropped == 0
    all_ids = set()
    for fold in range(1, 11):
        records = read_ellipse_coco(sets.fold_sets[fold])
        source = read_fold(FOLDS_DIR, fold)
        assert [r.file_name for r in records] == [f"images/{im.name}.png" for im in source]
        for rec, im in zip(records, source):
            assert rec.image_id not in all_ids
            all_ids.add(rec.image_id)
            img = cv2.imread(str(rec.path))
            assert img.shape[:2] == (rec.height, rec.width) and max(rec.width, rec.height) == 64
            ow, oh = cv2.imread(str(find_image(FIXTURE, im.name))).shape[1::-1]
            expected = transform_ellipses(im.ellipses, resize_affine(ow, oh, rec.width, rec.height))
            np.testing.assert_allclose(rec.ellipses, expected, atol=1e-9)
            assert np.all(rec.visibility == 1.0)
            # visible box = the whole ellipse's box cut at the image border (pixel edges)
            assert np.all(rec.boxes[:, :2] >= -0.5) and np.all(rec.boxes[:, 2] <= rec.width - 0.5)
            assert np.all(rec.boxes[:, 3] <= rec.height - 0.5)
            masks = rec.decode_masks()
            for m, e in zip(masks, rec.ellipses):
                np.testing.assert_array_equal(m, rasterize_ellipse(e, rec.width, rec.height))
        train = read_ellipse_coco(sets.train_sets[fold])
        assert {r.image_id for r in train}.isdisjoint({r.image_id for r in records})
        assert len(train) + len(records) == 15
    # the face cut by the right border of fold 4's first image: its box ends at the border
    rec = read_ellipse_coco(sets.fold_sets[4])[0]
    assert rec.boxes[0, 2] == pytest.approx(rec.width - 0.5)
    # a second call with the same settings reuses the data
    stamp = sets.fold_sets[1].stat().st_mtime_ns
    again = convert_folds(FIXTURE, FOLDS_DIR, data, image_size=64)
    assert sets.fold_sets[1].stat().st_mtime_ns == stamp and again.n_images == 15


def test_faces_outside_the_image_are_left_out():
    anns = face_annotations(np.array([[-40.0, 10.0, 8.0, 5.0, 0.0], [10.0, 10.0, 8.0, 5.0, 0.3]]), 32, 24)
    assert len(anns) == 1 and anns[0]["ellipse"][0] == 10.0 and anns[0]["visibility"] == 1.0
    assert anns[0]["area"] == int(rasterize_ellipse(np.array(anns[0]["ellipse"]), 32, 24).sum())


def test_cv_table_and_markdown():
    per_fold = {1: {"AP_theta_star": 60.0, "MR_theta_star": 20.0}, 2: {"AP_theta_star": 70.0, "MR_theta_star": 10.0}}
    table = cv_table(per_fold)
    assert table["AP_theta_star"] == {"folds": {1: 60.0, 2: 70.0}, "avg": 65.0}
    assert table["MR_theta_star"]["avg"] == 15.0
    md = cv_table_markdown(table, "mask_rcnn_plus")
    assert "| F-1 | F-2 | Avg. |" in md and "| 60.0 | 70.0 | 65.0 |" in md
    assert cv_table({1: {"AP_theta_star": None, "MR_theta_star": 5.0}})["AP_theta_star"]["avg"] is None


def _tiny_train_config() -> TrainConfig:
    model = ModelConfig(image_size=64, anchor_sizes=((8,), (16,), (32,), (64,)), rpn_pre_nms_top_n_train=50,
                        rpn_post_nms_top_n_train=20, rpn_pre_nms_top_n_test=30, rpn_post_nms_top_n_test=10,
                        rpn_batch_size_per_image=16, box_batch_size_per_image=16, representation_size=32,
                        detections_per_img=5)
    return TrainConfig(model=model, batch_size=2, max_iters=1, warmup_iters=0, augment=False, log_every=1,
                       checkpoint_every=1000, amp=False)


def test_cross_validation_trains_and_evaluates_a_fold(tmp_path):
    """One fold end to end with Mask R-CNN+: conversion, detector.train on the nine other folds
    (1 iteration), weights, detector.inference on the fold, metrics, table."""
    cfg = _tiny_train_config()
    cfg.model.architecture = "mask_rcnn_plus"
    out = tmp_path / "cv"
    summary = cross_validate(FIXTURE, FOLDS_DIR, out, cfg, folds=[1], device="cpu", progress=False)
    assert summary["method"] == "mask_rcnn_plus"
    assert (out / "runs" / "fold-01" / "model.safetensors").is_file()
    metrics = json.loads((out / "folds" / "fold-01" / "metrics.json").read_text())
    assert {"AP_theta_star", "MR_theta_star", "APtheta@10", "APtheta@2"} <= set(metrics)
    preds = json.loads((out / "folds" / "fold-01" / "predictions.json").read_text())
    assert all(len(p["ellipse"]) == 5 and 0 <= p["score"] <= 1 for p in preds)
    assert summary["table"]["AP_theta_star"]["folds"] == {1: metrics["AP_theta_star"]}
    assert (out / "fddb_cv.md").read_text().startswith("| Method | Metric | F-1 | Avg. |")
    # a rerun finds the fold done and neither retrains nor re-evaluates
    stamp = (out / "folds" / "fold-01" / "metrics.json").stat().st_mtime_ns
    cross_validate(FIXTURE, FOLDS_DIR, out, cfg, folds=[1], device="cpu", progress=False,
                   trainer=lambda *a: pytest.fail("retrained a finished fold"))
    assert (out / "folds" / "fold-01" / "metrics.json").stat().st_mtime_ns == stamp
    # results of another config never mix into this folder
    other = _tiny_train_config()
    other.lr = 0.5
    with pytest.raises(InputError, match="different training config"):
        cross_validate(FIXTURE, FOLDS_DIR, out, other, folds=[2], device="cpu", progress=False)


def test_command_line(tmp_path, capsys):
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps(_tiny_train_config().to_dict()))
    rc = main(["--fddb-root", str(FIXTURE), "--folds-dir", str(FOLDS_DIR), "--out", str(tmp_path / "o"),
               "--config", str(cfg), "--convert-only", "--no-progress"])
    assert rc == 0 and json.loads(capsys.readouterr().out)["n_images"] == 15
    rc = main(["--fddb-root", str(FIXTURE), "--folds-dir", str(tmp_path / "missing"), "--out", str(tmp_path / "o2"),
               "--config", str(cfg), "--convert-only"])
    assert rc == 2 and "no such file" in capsys.readouterr().err
    rc = main(["--fddb-root", str(FIXTURE), "--folds-dir", str(FOLDS_DIR), "--out", str(tmp_path / "o3"),
               "--config", str(cfg), "--folds", "0,11"])
    assert rc == 2 and "--folds" in capsys.readouterr().err
