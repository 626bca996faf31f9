"""The tables pipeline: row configs, the paper's numbers, rendering with ordering checks, curves,
and the Fig. 7 study's matching."""
import json

import numpy as np
import pytest

from detector.baselines import build_detector
from detector.config import TrainConfig
from eval import table_render, tables
from eval.regression_study import STRATEGIES, matched_errors, study_train_config, summarise
from eval.table_rows import (DATASETS, PAPER_SOE, PAPER_SOF, ROWS, SOE_COLUMNS, SOF_COLUMNS, TRAIN_ORDER,
                             profile_train_config, row_by_key)
from quadric_slam.detection_metrics import (average_precision, log_average_miss_rate, miss_rate_fppi_curve,
                                            precision_recall_curve)


@pytest.mark.parametrize("profile", ["cpu", "paper"])
@pytest.mark.parametrize("dataset", list(DATASETS))
def test_every_row_is_a_valid_training_config(profile, dataset):
    for row in ROWS:
        cfg = TrainConfig.from_dict(profile_train_config(profile, dataset, row))
        assert cfg.model.architecture == row.model.get("architecture", "ellipse_rcnn")
    budgets = {profile_train_config(profile, dataset, r)["max_iters"] for r in ROWS}
    assert len(budgets) == 1  # the same budget for every row of a profile


def test_rows_are_the_paper_ablations():
    full, star = row_by_key("ellipse_rcnn"), row_by_key("ellipse_rcnn_star")
    assert full.model == {} and star.model["concat_ellipse_features"] is False
    assert row_by_key("deepparts_plus").model["deepparts_patterns"] == 45
    senet = row_by_key("senet_plus").model
    assert senet["attention"] and not senet["occlusion_head"]
    assert not row_by_key("ellipse_rcnn_minus").model["refine_region"]
    assert set(TRAIN_ORDER) == {r.key for r in ROWS}
    assert tables.selected_rows("all", "sof") == list(TRAIN_ORDER)
    assert tables.selected_rows(None, "soe") == [k for k in TRAIN_ORDER if k != "mask_rcnn_visible"]
    assert tables.selected_rows("senet_plus,ellipse_rcnn", "soe") == ["senet_plus", "ellipse_rcnn"]
    for paper, cols in ((PAPER_SOF, SOF_COLUMNS), (PAPER_SOE, SOE_COLUMNS)):
        assert all(len(v) == len(cols) for v in paper.values())
        assert paper["ellipse_rcnn"][0] > paper["mask_rcnn_plus"][0]
    for row in ROWS:  # each row builds
        build_detector(TrainConfig.from_dict(profile_train_config("cpu", "sof", row)).model)


def test_unknown_rows_and_profiles_are_refused(tmp_path, capsys):
    with pytest.raises(ValueError, match="unknown table row"):
        tables.selected_rows("ellipse_rcnn,nope")
    with pytest.raises(ValueError, match="profile"):
        profile_train_config("gpu", "sof", ROWS[0])
    assert tables.main(["train", "--data", str(tmp_path / "missing")]) == 2
    assert "generate" in capsys.readouterr().err


def test_train_command_uses_torchrun_for_several_processes(tmp_path):
    one = tables.train_command(tmp_path / "c.json", tmp_path, tmp_path / "o", False, 1)
    many = tables.train_command(tmp_path / "c.json", tmp_path, tmp_path / "o", True, 4)
    assert one[1:4] == ["-m", "detector", "train"]
    assert "torch.distributed.run" in many and "--nproc_per_node=4" in many and many[-1] == "--resume"


def _fake_row(key: str, ap: float) -> dict:
    m = {c: (ap if c.startswith("AP") else 100 - ap) for c in SOF_COLUMNS}
    m.update({"AP50:95": ap, "MRbox_star": 100 - ap, "MRbox@0.70": 90 - ap, "MRbox@0.80": 95 - ap})
    r = np.linspace(0, 0.8, 5)
    return {"row": key, "method": row_by_key(key).name, "marks": row_by_key(key).marks, "set": "x.json",
            "n_images": 10, "metrics": m, "standard": {"AP50": ap, "AP75": ap, "AP50:95": ap},
            "curves_iou": 0.7, "curves": {"recall": list(r), "precision": list(1 - r / 2), "fppi": list(r * 3),
                                          "miss_rate": list(1 - r)},
            "training": {"iterations": 800, "batch_size": 8, "device": "cpu", "threads": 2, "images_per_sec": 9.0,
                         "wall_seconds": 600.0},
            "train_config": profile_train_config("cpu", "sof", row_by_key(key)), "weights_sha256": "abc",
            "ms_per_image": 30.0}


def test_render_writes_the_tables_and_checks_the_ordering(tmp_path):
    folder = tmp_path / "cpu" / "sof"
    folder.mkdir(parents=True)
    aps = {"mask_rcnn_plus": 20, "ellipse_rcnn_minus": 30, "ellipse_rcnn_minus_r": 25, "ellipse_rcnn": 40}
    for key, ap in aps.items():
        row = _fake_row(key, ap)
        if key == "mask_rcnn_plus":  # its box head's own whole-object boxes
            row["box_output"] = {"MRbox_star": 55.5, "MRbox@0.70": 44.4, "MRbox@0.80": 66.6}
        (folder / f"{key}.json").write_text(json.dumps(row))
    mean = {"rotation_error_deg": 20.0, "position_error_cm": 1.5, "size_error_percent": 9.0}
    t3d = {"command": "eval_3d", "rows": [{"label": "Mask R-CNN+, 3 views", "summary": {
        "mean": mean, "recall": 0.9, "elongated_mean": {"long_axis_error_deg": 7.0}}}],
        "paper": {"Mask R-CNN+": {"rotation_error_deg": 37.2, "position_error_cm": 3.3, "size_error_percent": 28.5}}}
    (folder / "table_3d.json").write_text(json.dumps(t3d))
    doc = table_render.render_tables("cpu", "sof", tmp_path)
    md = (folder / "table.md").read_text()
    assert "| Mask R-CNN+, 3 views | 20.0 | 1.50 | 9.0 | 7.0 | 90.0 % |" in md and "*37.2*" in md
    assert (folder / "curves.png").stat().st_size > 1000
    assert "| Mask R-CNN-bbox | Mask R-CNN+, box head | ours | 55.5 | 44.4 | 66.6 |" in md
    assert "| | Mask R-CNN+, ellipses | ours | 80.0 | 70.0 | 75.0 |" in md
    assert "*41.2*" in md and "not trained yet" in md  # the paper's row; DeepParts+ is missing
    checks = {(c["row"], c["base"]): c for c in doc["ordering_checks"]}
    # R made things worse in this fake: every metric lost, and said so
    assert checks[("ellipse_rcnn_minus_r", "ellipse_rcnn_minus")]["wins"] == 0
    assert checks[("ellipse_rcnn", "mask_rcnn_plus")]["wins"] == len(SOF_COLUMNS)
    assert "worse on" in md
    assert json.loads((folder / "table.json").read_text())["rows"]["ellipse_rcnn"]["paper"]["AP_star"] == 41.2
    with pytest.raises(ValueError, match="no evaluated rows"):
        table_render.render_tables("cpu", "soe", tmp_path)


def test_curves_agree_with_ap_and_mr():
    rng = np.random.default_rng(0)
    scores, tp = rng.uniform(size=200), rng.uniform(size=200) < 0.6
    recall, precision = precision_recall_curve(scores, tp, 150)
    assert np.all(np.diff(recall) >= 0) and np.all(np.diff(precision) <= 1e-12)
    q = [precision[np.searchsorted(recall, t)] if t <= recall[-1] else 0.0 for t in np.linspace(0, 1, 101)]
    assert np.mean(q) == pytest.approx(average_precision(scores, tp, 150))
    fppi, miss = miss_rate_fppi_curve(scores, tp, 150, 40)
    assert fppi[-1] == pytest.approx((~tp).sum() / 40) and miss[-1] == pytest.approx(1 - tp.sum() / 150)
    refs = np.logspace(-2, 0, 9)
    f = np.concatenate([[-np.inf], fppi])
    m = np.concatenate([[1.0], miss])
    mr = np.exp(np.mean(np.log(np.maximum(m[np.searchsorted(f, refs, side="right") - 1], 1e-10))))
    assert mr == pytest.approx(log_average_miss_rate(scores, tp, 150, 40))


def test_study_strategies_are_cumulative_and_valid():
    cfgs = {k: TrainConfig.from_dict(study_train_config(k)).model for k in STRATEGIES}
    assert cfgs["a"].feature_region == "resized_box" and cfgs["b"].feature_region == "extended_square"
    assert not cfgs["b"].angle_rectification and cfgs["c"].angle_rectification
    assert not cfgs["c"].refine_region and cfgs["d"].refine_region
    assert not cfgs["d"].visibility_scale and cfgs["e"].visibility_scale
    assert all(not c.occlusion_head and not c.attention for c in cfgs.values())


def test_study_matches_each_gt_to_the_best_covering_prediction():
    anns = [{"image_id": 1, "bbox": [10, 10, 20, 20], "ellipse": [20, 20, 12, 8, 0.5]},
            {"image_id": 1, "bbox": [60, 60, 20, 10], "ellipse": [70, 65, 12, 6, -1.2]}]
    preds = [{"image_id": 1, "bbox": [11, 10, 20, 20], "score": 0.9, "ellipse": [20, 20, 13, 8, 0.6]},
             {"image_id": 1, "bbox": [10, 10, 19, 20], "score": 0.5, "ellipse": [20, 20, 30, 8, -1.0]},
             {"image_id": 1, "bbox": [0, 90, 5, 5], "score": 0.99, "ellipse": [2, 92, 3, 2, 0.0]}]
    err = matched_errors(anns, preds)
    assert len(err["gt_theta"]) == 1  # the second GT has no prediction over its box
    assert err["pred_theta"][0] == pytest.approx(0.6)  # the higher score of the two covering ones
    assert err["rel_a"][0] == pytest.approx(1 / 12)
    s = summarise(err, 2)
    assert s["n_matched"] == 1 and s["median_angle_error_deg"] == pytest.approx(np.degrees(0.1))


def test_box_outputs_are_scored_by_their_own_boxes_not_the_ellipses():
    from eval.metrics import compute_metrics, parse_ground_truth
    from eval.table_eval import box_output_mr
    from quadric_slam.ellipse import ellipse_bbox

    images, anns, good_box, good_ellipse = [], [], [], []
    for i in range(6):
        e = [30.0 + 5 * i, 40.0, 14.0, 8.0, 0.4]
        x0, y0, x1, y1 = (float(v) for v in ellipse_bbox(np.array([e]))[0])
        images.append({"id": i + 1, "file_name": f"{i}.png", "width": 128, "height": 128})
        anns.append({"id": i + 1, "image_id": i + 1, "category_id": 1, "ellipse": e, "bbox": [0, 0, 1, 1]})
        # the GT ellipse's enclosing box with an ellipse elsewhere / the GT ellipse with a box elsewhere
        good_box.append({"image_id": i + 1, "category_id": 1, "score": 0.9, "ellipse": [100.0, 100.0, 10.0, 6.0, 0.0],
                         "bbox": [x0, y0, x1 - x0, y1 - y0]})
        good_ellipse.append({"image_id": i + 1, "category_id": 1, "score": 0.9, "ellipse": e,
                             "bbox": [90.0, 90.0, 20.0, 20.0]})
    gt = parse_ground_truth({"images": images, "annotations": anns})
    scored = box_output_mr(gt, good_box)
    assert set(scored) == {"MRbox_star", "MRbox@0.70", "MRbox@0.80"} and scored["MRbox_star"] < 1.0
    assert compute_metrics(gt, good_box)["MRbox_star"] > 99.0  # its ellipses' boxes miss every object
    assert box_output_mr(gt, good_ellipse)["MRbox_star"] > 99.0
