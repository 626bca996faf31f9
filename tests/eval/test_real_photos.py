"""``python -m eval real-photos`` and ``python -m eval rof-table`` (eval.real_photos, eval.rof_table)."""
from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from eval import real_photos as rp
from eval import rof_table as rt
from quadric_slam.detection_metrics import Criteria, box_iou_matrix, match_sorted_detections


def _image(boxes, scores, pred_boxes=None, gt_ellipses=None, pred_ellipses=None, w=100, h=80):
    gt = np.asarray(boxes, float).reshape(-1, 4)
    pb = gt if pred_boxes is None else np.asarray(pred_boxes, float).reshape(-1, 4)
    return rp.SplitImage(1, w, h, gt,
                         np.full((len(gt), 5), np.nan) if gt_ellipses is None else np.asarray(gt_ellipses, float),
                         np.zeros((len(pb), 5)) if pred_ellipses is None else np.asarray(pred_ellipses, float),
                         pb, np.asarray(scores, float))


# --------------------------------------------------------------------------- matching and F1


def test_f1_perfect():
    gt = [[0, 0, 10, 10], [20, 20, 40, 40]]
    m = rp.threshold_metrics([_image(gt, [0.9, 0.8])], "boxes")
    assert (m["tp"], m["fp"], m["fn"]) == (2, 0, 0)
    assert m["precision"] == m["recall"] == m["f1"] == 1.0


def test_f1_one_false_positive_and_one_false_negative():
    gt = [[0, 0, 10, 10], [20, 20, 40, 40]]
    pred = [[0, 0, 10, 10], [60, 60, 70, 70]]  # one hit, one far off
    m = rp.threshold_metrics([_image(gt, [0.9, 0.8], pred)], "boxes")
    assert (m["tp"], m["fp"], m["fn"]) == (1, 1, 1)
    assert m["precision"] == m["recall"] == m["f1"] == 0.5


def test_sliver_gt_is_ignored():
    gt = [[0, 0, 10, 10], [50, 0, 53, 30]]  # the second is 3 px wide: a sliver
    pred = [[0, 0, 10, 10], [50, 0, 53, 30]]
    m = rp.threshold_metrics([_image(gt, [0.9, 0.8], pred)], "boxes")
    assert (m["tp"], m["fp"], m["fn"], m["ignored_predictions"], m["ignored_gt"]) == (1, 0, 0, 1, 1)
    assert m["f1"] == 1.0
    # a missed sliver is no false negative either
    m = rp.threshold_metrics([_image(gt, [0.9], pred[:1])], "boxes")
    assert (m["tp"], m["fp"], m["fn"]) == (1, 0, 0)


def test_score_threshold():
    gt = [[0, 0, 10, 10], [20, 20, 40, 40]]
    m = rp.threshold_metrics([_image(gt, [0.9, 0.3])], "boxes", score_thresh=0.5)
    assert (m["tp"], m["fp"], m["fn"]) == (1, 0, 1)
    assert m["f1"] == pytest.approx(2 / 3)
    m = rp.threshold_metrics([_image(gt, [0.9, 0.3])], "boxes", score_thresh=0.2)
    assert m["f1"] == 1.0


def test_f1_is_zero_when_nothing_is_found():
    m = rp.threshold_metrics([_image([[0, 0, 10, 10]], [], np.zeros((0, 4)))], "boxes")
    assert m["precision"] is None and m["recall"] == 0.0 and m["f1"] == 0.0


def test_match_boxes_follows_the_engine_rule():
    rng = np.random.default_rng(3)
    for _ in range(20):
        xy = rng.uniform(0, 50, (6, 2))
        gt = np.hstack([xy, xy + rng.uniform(3, 20, (6, 2))])
        pred = gt[rng.integers(0, 6, 9)] + rng.normal(0, 2, (9, 4))
        scores = rng.uniform(0, 1, 9)
        ig = rp.sliver_mask(gt)
        pairs, ignored = rp.match_boxes(gt, pred, scores, 0.5, ig)
        order = np.argsort(-scores, kind="mergesort")
        matched, eng_ignored = match_sorted_detections(box_iou_matrix(pred[order], gt), Criteria.of([0.5]), ig)
        tp = np.zeros(9, bool)
        tp[[p for p, _ in pairs]] = True
        assert np.array_equal(tp[order], matched[0] & ~eng_ignored[0])
        assert np.array_equal(ignored[order], eng_ignored[0])
        assert len({g for _, g in pairs}) == len(pairs)


def test_center_error_fraction_of_radius():
    gt_e = [[50, 40, 10, 10, 0.0]]
    gt_b = [[40, 30, 60, 50]]
    pred_e = [[53, 40, 10, 10, 0.0]]  # 3 px off: 0.3 of the radius
    im = _image(gt_b, [0.9], np.zeros((1, 4)), gt_e, pred_e)
    m = rp.threshold_metrics([im], "circles")
    assert m["tp"] == 1
    assert m["median_center_error_px"] == pytest.approx(3.0)
    assert m["median_center_error_frac_radius"] == pytest.approx(0.3)


def test_ellipse_box_of_a_rotated_ellipse_and_clipping():
    half = math.sqrt((20 ** 2 + 10 ** 2) / 2)  # theta = 45 deg: both half-extents sqrt((a^2 + b^2) / 2)
    b = rp.clipped_ellipse_boxes(np.array([[50, 40, 20, 10, math.pi / 4]]), 200, 200)
    assert b[0] == pytest.approx([50 - half, 40 - half, 50 + half, 40 + half])
    b = rp.clipped_ellipse_boxes(np.array([[50, 40, 20, 10, 0.0]]), 200, 200)
    assert b[0] == pytest.approx([30, 30, 70, 50])
    b = rp.clipped_ellipse_boxes(np.array([[5, 75, 20, 10, 0.0]]), 100, 80)  # crosses the left and bottom edges
    assert b[0] == pytest.approx([-0.5, 65, 25, 79.5])


def test_box_ap_by_the_engine():
    gt = [[0, 0, 10, 10], [20, 20, 40, 40], [50, 0, 52, 30]]
    pred = [[0, 0, 10, 10], [20, 20, 40, 40], [60, 60, 70, 70]]
    ap = rp.box_ap([_image(gt, [0.9, 0.8, 0.1], pred)], "boxes")
    assert ap["AP50"] == pytest.approx(100.0) and ap["AP50:95"] == pytest.approx(100.0)
    ap = rp.box_ap([_image(gt, [0.9, 0.1, 0.8], pred)], "boxes")  # the FP above a TP
    assert ap["AP50"] < 100.0


# --------------------------------------------------------------------------- the command on a fake split

W, H = 64, 48
CIRCLES = {1: [[20.0, 20.0, 8.0, 8.0, 0.0], [45.0, 25.0, 6.0, 6.0, 0.0], [58.0, 40.0, 9.0, 9.0, 0.0]],
           2: [[30.0, 24.0, 10.0, 10.0, 0.0]]}


def _clipped_box(c):
    x0, y0 = max(c[0] - c[2], -0.5), max(c[1] - c[2], -0.5)
    x1, y1 = min(c[0] + c[2], W - 0.5), min(c[1] + c[2], H - 0.5)
    return [x0, y0, x1 - x0, y1 - y0]


def _write_split(folder, boxes_only=False):
    (folder / "images").mkdir(parents=True)
    images, anns = [], []
    for iid, circles in CIRCLES.items():
        img = np.full((H, W, 3), 10 * iid, np.uint8)  # the pixel value tells the fake detector the image
        cv2.imwrite(str(folder / "images" / f"im{iid}.png"), img)
        images.append({"id": iid, "file_name": f"im{iid}.png", "width": W, "height": H})
        for c in circles:
            a = {"id": len(anns) + 1, "image_id": iid, "category_id": 1, "bbox": _clipped_box(c), "iscrowd": 0}
            if not boxes_only:
                a["ellipse"] = c
            anns.append(a)
    if boxes_only:  # a sliver at the crop edge
        anns.append({"id": len(anns) + 1, "image_id": 2, "category_id": 1, "bbox": [-0.5, 10.0, 2.5, 20.0],
                     "iscrowd": 0})
    path = folder / "annotations.json"
    path.write_text(json.dumps({"images": images, "annotations": anns, "categories": [{"id": 1, "name": "fruit"}]}))
    return path


class _GTDetector:
    """Returns each image's GT (by its pixel value) as the predictions, plus the sliver for box-only sets."""

    device = "cpu"
    weights_path = None
    metadata = {"iterations": 123, "train_config": {"batch_size": 4, "crop_size": 160}}

    def predict(self, images, batch_size=8, score_thresh=None, scale=None, fruit_px=None, flip=False):
        out = []
        for im in images:
            c = np.array(CIRCLES[int(im[0, 0, 0]) // 10], float)
            boxes = np.array([_clipped_box(x) for x in c])
            boxes[:, 2:] += boxes[:, :2]
            out.append({"ellipses": c, "scores": np.linspace(0.9, 0.6, len(c)), "visible_boxes": boxes,
                        "sigmas": np.full((len(c), 5), 0.5), "scale": 0.8})
        return out


@pytest.fixture
def fake_detector(monkeypatch):
    from detector.inference import EllipseDetector

    monkeypatch.setattr(EllipseDetector, "load", classmethod(lambda cls, weights=None, device=None: _GTDetector()))


def test_real_photos_on_a_circle_split(tmp_path, fake_detector):
    set_path = _write_split(tmp_path / "split")
    out = tmp_path / "out"
    assert rp.main(["--set", str(set_path), "--out", str(out), "--figure", "2"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["split_kind"] == "circles" and m["n_images"] == 2 and m["n_gt"] == 4
    t = m["at_threshold"]
    assert t["f1"] == 1.0 and t["precision"] == 1.0 and t["recall"] == 1.0
    assert t["median_center_error_px"] == 0.0 and t["median_center_error_frac_radius"] == 0.0
    assert m["box_ap"]["AP50"] == pytest.approx(100.0)
    em = m["ellipse_metrics"]
    assert em["AP_star"] == pytest.approx(100.0) and em["MR_star"] == pytest.approx(0.0, abs=1e-6)
    assert {"AP@0.70", "AP@0.80", "AP@0.90", "MR@0.70", "MR@0.80"} <= set(em)
    assert em["AP_theta_star"] == rp.UNDEFINED_CIRCLES and not any(k.startswith("APtheta@") for k in em)
    assert m["timing"]["mean_scale"] == pytest.approx(0.8) and m["timing"]["seconds_per_image"] >= 0
    assert m["budget"] == {"iterations": 123, "batch_size": 4, "crop_size": 160, "train_set": None}
    preds = json.loads((out / "predictions.json").read_text())
    assert len(preds) == 4 and {"image_id", "ellipse", "bbox", "score", "sigma", "category_id"} <= set(preds[0])
    assert "undefined (circles)" in (out / "metrics.md").read_text()
    fig = cv2.imread(str(out / "detections.png"))
    assert fig is not None and fig.shape[1] >= 2 * 2 * W  # two tiles, drawn 2x


def test_real_photos_on_a_box_only_split(tmp_path, fake_detector):
    set_path = _write_split(tmp_path / "split", boxes_only=True)
    out = tmp_path / "out"
    assert rp.main(["--set", str(set_path), "--out", str(out), "--fruit-px", "20"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["split_kind"] == "boxes" and m["ellipse_metrics"] is None
    t = m["at_threshold"]
    assert t["f1"] == 1.0 and t["ignored_gt"] == 1 and "median_center_error_px" not in t
    assert m["box_ap"]["AP50"] == pytest.approx(100.0)
    assert not (out / "detections.png").exists()


def test_missing_set_file_exits_2_with_one_line(tmp_path, capsys):
    code = rp.main(["--set", str(tmp_path / "nope.json"), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.startswith("error:") and "nope.json" in err and len(err.splitlines()) == 1


def test_bad_option_exits_2(tmp_path, capsys):
    assert rp.main(["--set", "x.json", "--out", str(tmp_path), "--iou", "1.5"]) == 2
    assert "--iou" in capsys.readouterr().err


# --------------------------------------------------------------------------- rof-table


def _metrics(ap, f1, iterations):
    em = {"AP_star": ap, "AP@0.70": ap + 20, "AP@0.75": ap + 10, "AP@0.80": ap, "AP@0.85": ap - 5, "AP@0.90": ap - 10,
          "MR_star": 100 - ap, "MR@0.70": 80 - ap, "MR@0.80": 100 - ap, "AP_theta_star": rp.UNDEFINED_CIRCLES}
    return {"set": "acfr_apples/val/annotations.json", "split_kind": "circles", "n_images": 112,
            "at_threshold": {"score_thresh": 0.5, "iou": 0.5, "f1": f1}, "ellipse_metrics": em,
            "budget": {"iterations": iterations, "batch_size": 4, "crop_size": 160, "train_set": None},
            "weights": f"runs/w{iterations}.safetensors", "timing": {"seconds_per_image": 0.1}}


def test_rof_table_rendering(tmp_path):
    a, b = tmp_path / "a" / "metrics.json", tmp_path / "b" / "metrics.json"
    for p, m in ((a, _metrics(30.0, 0.61, 500)), (b, _metrics(41.5, 0.734, 700))):
        p.parent.mkdir()
        p.write_text(json.dumps(m))
    out = tmp_path / "rof" / "table.md"
    assert rt.main(["--results", str(a), str(b), "--labels", "Mask R-CNN+", "Ellipse R-CNN", "--out", str(out)]) == 0
    md = out.read_text()
    lines = md.splitlines()
    ours = next(x for x in lines if x.startswith("| Ellipse R-CNN |"))
    assert "| ours | 41.5 | 61.5 | 41.5 | 58.5 | 38.5 | 58.5 | 73.4 | undefined (circles) |" in ours
    paper = lines[lines.index(ours) + 1]
    assert paper.startswith("| | | | | *paper* | *45.8* | *78.2* | *48.9* | *58.1* | *24.6* | *56.9* | – | *40.7* |")
    assert any(x.startswith("| Mask R-CNN+ | -- | -- | -- | ours | 30.0") for x in lines)
    assert "*33.4*" in md and "undefined (circles)" in md and "no axis angle" in md
    assert "500 iterations of batch 4, crops of 160 px" in md and "700 iterations" in md
    obj = json.loads(out.with_suffix(".json").read_text())
    assert [r["paper_row"] for r in obj["rows"]] == ["mask_rcnn_plus", "ellipse_rcnn"]
    assert obj["rows"][1]["ours"]["F1"] == pytest.approx(73.4)


def test_rof_table_label_count_and_bad_file(tmp_path, capsys):
    p = tmp_path / "m.json"
    p.write_text(json.dumps(_metrics(30.0, 0.5, 1)))
    assert rt.main(["--results", str(p), "--labels", "a", "b", "--out", str(tmp_path / "t.md")]) == 2
    assert rt.main(["--results", str(tmp_path / "missing.json"), "--out", str(tmp_path / "t.md")]) == 2
    assert "missing.json" in capsys.readouterr().err


def test_paper_rows_resolve():
    assert rt.paper_row("Ellipse R-CNN").key == "ellipse_rcnn"
    assert rt.paper_row("Ellipse R-CNN-").key == "ellipse_rcnn_minus"
    assert rt.paper_row("Ellipse R-CNN- R").key == "ellipse_rcnn_minus_r"
    assert rt.paper_row("senet_plus").key == "senet_plus"
    assert rt.paper_row("Mask R-CNN*") is None  # not in the paper's ROF table
    assert rt.paper_row("something else") is None
