"""Table FDDB: the rows' configs, the fold order, the rendered table and figure, and the reader on
the real FDDB folds (when ../shared/data/real/fddb is there)."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from detector.config import TrainConfig
from eval.fddb import convert_folds, parse_folds, read_fold
from eval.fddb_render import PAPER_R_GAIN, build_table, pick_figure_images, render_table, table_markdown
from eval.fddb_table import FDDB_ROWS, PAPER_FDDB, data_dir, fddb_train_config, main, record_dir, row_dir
from quadric_slam.errors import InputError

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "fddb"
REAL_FDDB = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real" / "fddb"


def test_rows_differ_only_in_their_switches_and_share_the_budget():
    cfgs = {k: fddb_train_config("cpu", k) for k in FDDB_ROWS}
    for c in cfgs.values():
        TrainConfig.from_dict(c)  # valid
        assert c["model"]["image_size"] == 256 and c["init_modules"] == ["backbone", "rpn"]
    strip = lambda c: {k: v for k, v in c.items() if k != "model"}  # noqa: E731
    assert strip(cfgs["mask_rcnn_plus"]) == strip(cfgs["ellipse_rcnn_minus"]) == strip(cfgs["ellipse_rcnn_minus_r"])
    assert cfgs["mask_rcnn_plus"]["model"]["architecture"] == "mask_rcnn_plus"
    minus, minus_r = cfgs["ellipse_rcnn_minus"]["model"], cfgs["ellipse_rcnn_minus_r"]["model"]
    assert {k for k in {*minus, *minus_r} if minus.get(k) != minus_r.get(k)} == {"refine_region"}
    assert not minus["occlusion_head"] and not minus["attention"]
    paper = fddb_train_config("paper", "ellipse_rcnn_minus_r")
    assert paper["max_iters"] == 30000 and paper["optimizer"] == "sgd"
    with pytest.raises(ValueError):
        fddb_train_config("cpu", "ellipse_rcnn")  # not a row of Table FDDB


def test_fold_lists():
    assert parse_folds(None) == list(range(1, 11))
    assert parse_folds("6-10") == [6, 7, 8, 9, 10]
    assert parse_folds("3,1-2") == [1, 2, 3]
    for bad in ("0-3", "11", "a", "2-x"):
        with pytest.raises(InputError, match="--folds"):
            parse_folds(bad)


def test_paper_numbers_average_as_printed():
    for ap, mr in PAPER_FDDB.values():
        assert abs(np.mean(ap[:10]) - ap[10]) < 0.06 and abs(np.mean(mr[:10]) - mr[10]) < 0.06
    gain_ap = PAPER_FDDB["ellipse_rcnn_minus_r"][0][10] - PAPER_FDDB["ellipse_rcnn_minus"][0][10]
    gain_mr = PAPER_FDDB["ellipse_rcnn_minus_r"][1][10] - PAPER_FDDB["ellipse_rcnn_minus"][1][10]
    assert (gain_ap == pytest.approx(PAPER_R_GAIN["AP_theta_star"])
            and gain_mr == pytest.approx(PAPER_R_GAIN["MR_theta_star"]))


def _fake_fold(tmp: Path, key: str, fold: int, ap: float, mr: float, preds: list | None = None) -> None:
    """A finished fold: its metrics in the record (``tmp/results``), its predictions in ``tmp/runs``."""
    for d in (record_dir(tmp / "results", "cpu", key), row_dir(tmp / "runs", "cpu", key)):
        (d / "folds" / f"fold-{fold:02d}").mkdir(parents=True, exist_ok=True)
    (record_dir(tmp / "results", "cpu", key) / "folds" / f"fold-{fold:02d}" / "metrics.json").write_text(
        json.dumps({"AP_theta_star": ap, "MR_theta_star": mr, "AP_star": ap + 1, "AP@0.75": ap + 2, "AP50:95": ap + 3}))
    (row_dir(tmp / "runs", "cpu", key) / "folds" / f"fold-{fold:02d}" / "predictions.json").write_text(
        json.dumps(preds or []))


def test_table_averages_over_the_folds_every_row_has(tmp_path):
    for f in (1, 2):
        _fake_fold(tmp_path, "mask_rcnn_plus", f, 50 + f, 20)
        _fake_fold(tmp_path, "ellipse_rcnn_minus", f, 60 + f, 16)
        _fake_fold(tmp_path, "ellipse_rcnn_minus_r", f, 63 + 2 * f, 12 + f)
    _fake_fold(tmp_path, "ellipse_rcnn_minus_r", 3, 99, 1)  # only one row has fold 3: not in the averages
    t = build_table(tmp_path / "results", "cpu")
    assert t["folds_done"] == [1, 2]
    r = t["rows"]["ellipse_rcnn_minus_r"]["ours"]["AP_theta_star"]
    assert r["folds"][3] == 99 and r["avg"] == pytest.approx(66.0)
    gain = t["r_gain"]["AP_theta_star"]
    assert gain["folds"][1] == pytest.approx(4) and gain["folds"][2] == pytest.approx(5) and gain["folds"][3] is None
    assert gain["avg"] == pytest.approx(4.5) and gain["folds_better"] == 2
    mr = t["r_gain"]["MR_theta_star"]
    assert mr["avg"] == pytest.approx(-2.5) and mr["folds_better"] == 2  # lower MR is better
    md = table_markdown(t)
    assert "| Ellipse R-CNN- | AP<sup>Θ</sup><sub>★</sub> | ✓ | ours | 65.0 | 67.0 | 99.0 | – |" in md
    assert "*71.8*" in md and "*19.1*" in md  # the paper's averages beside ours
    assert "+4.5 | 2 of 2 | +5.5 |" in md


def test_render_writes_table_and_figure(tmp_path):
    runs, results = tmp_path / "runs", tmp_path / "results"
    sets = convert_folds(FIXTURE, FIXTURE / "FDDB-folds", data_dir(runs, "cpu"), 256)
    fold1 = json.loads(sets.fold_sets[1].read_text())
    gt = [{"image_id": a["image_id"], "ellipse": a["ellipse"], "score": 0.9, "category_id": 1}
          for a in fold1["annotations"]]
    for k in FDDB_ROWS:
        _fake_fold(tmp_path, k, 1, 60, 15, gt)
    md = render_table(runs, results, "cpu")
    assert md == results / "cpu" / "fddb" / "table.md" and md.is_file()
    assert json.loads((results / "cpu" / "fddb" / "table.json").read_text())["folds_done"] == [1]
    fig = cv2.imread(str(results / "cpu" / "fddb" / "figure.png"))
    assert fig is not None and fig.shape[0] > 3 * 256  # one row of tiles per method
    # the command renders too, and refuses rows that are not in the table
    assert main(["render", "--runs", str(runs), "--results", str(results)]) == 0
    assert main(["render", "--rows", "senet_plus", "--runs", str(runs), "--results", str(results)]) == 2


def test_figure_puts_faces_cut_by_the_border_first():
    from detector.coco_format import parse_ellipse_coco

    anns = [(1, [50, 50, 20, 10, 0]), (2, [95, 50, 20, 10, 0]), (3, [30, 30, 10, 5, 0]), (3, [70, 70, 10, 5, 0])]
    fold = parse_ellipse_coco({
        "images": [{"id": i, "file_name": f"{i}.png", "width": 100, "height": 100} for i in (1, 2, 3)],
        "annotations": [{"id": j, "image_id": i, "category_id": 1, "bbox": [0, 0, 1, 1], "ellipse": e}
                        for j, (i, e) in enumerate(anns, start=1)],
        "categories": [{"id": 1, "name": "object"}]})
    assert [im.id for im in pick_figure_images(fold, 3)] == [2, 3, 1]


@pytest.mark.skipif(not (REAL_FDDB / "FDDB-folds").is_dir(), reason="the real FDDB folds are not here")
def test_reader_on_the_real_folds():
    """All ten real folds: 2,845 images, 5,171 faces, every image file there; FDDB's angle read as
    ours: faces are upright, so their major axis (the face's height) must be near vertical."""
    images = [im for f in range(1, 11) for im in read_fold(REAL_FDDB / "FDDB-folds", f)]
    assert len(images) == 2845 and sum(len(im.ellipses) for im in images) == 5171
    assert all((REAL_FDDB / "originalPics" / (im.name + ".jpg")).is_file() for im in images)
    e = np.concatenate([im.ellipses for im in images])
    assert np.all(e[:, 2] >= e[:, 3])
    vertical = np.abs(np.degrees(e[:, 4])) > 45.0
    assert vertical.mean() > 0.95


def test_cross_validation_record_goes_to_the_results_folder(tmp_path):
    """The record (config, per-fold metrics, table) in ``results_dir``; runs and predictions in OUT;
    a fold recorded there is not retrained, even when OUT is gone (a fresh machine)."""
    from detector.config import ModelConfig
    from eval.fddb import cross_validate

    model = ModelConfig(image_size=64, anchor_sizes=((8,), (16,), (32,), (64,)), rpn_pre_nms_top_n_train=50,
                        rpn_post_nms_top_n_train=20, rpn_pre_nms_top_n_test=30, rpn_post_nms_top_n_test=10,
                        rpn_batch_size_per_image=16, box_batch_size_per_image=16, representation_size=32,
                        detections_per_img=5, architecture="mask_rcnn_plus")
    cfg = TrainConfig(model=model, batch_size=2, max_iters=1, warmup_iters=0, augment=False, log_every=1,
                      checkpoint_every=1000, amp=False)
    out, rec = tmp_path / "runs", tmp_path / "record"
    cross_validate(FIXTURE, FIXTURE / "FDDB-folds", out, cfg, folds=[2], device="cpu", progress=False, results_dir=rec)
    assert (rec / "cv_config.json").is_file() and (rec / "folds" / "fold-02" / "metrics.json").is_file()
    assert (rec / "fddb_cv.md").is_file() and (out / "folds" / "fold-02" / "predictions.json").is_file()
    assert not (out / "folds" / "fold-02" / "metrics.json").exists() and not (out / "cv_config.json").exists()
    import shutil

    shutil.rmtree(out)
    summary = cross_validate(FIXTURE, FIXTURE / "FDDB-folds", out, cfg, folds=[2], device="cpu", progress=False,
                             results_dir=rec, trainer=lambda *a: pytest.fail("retrained a recorded fold"))
    assert list(summary["folds"]) == ["2"]
