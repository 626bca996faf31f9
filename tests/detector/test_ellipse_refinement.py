"""The second-stage refinement of final ellipses: its targets and their inverse, the choice of
samples, its fit (its neutral start: tests/detector/test_rescoring.py), the model's use of it and
the fitting script's --head refiner."""
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from detector.ellipse_refinement import (CORRECTION_SCALES, MAX_CORRECTION, ellipse_code, fit_refiner,
                                         refine_ellipses, refinement_targets, sample_box_iou, select_refinement_targets,
                                         target_ellipses)
from quadric_slam.detection_metrics import box_iou_matrix, paired_box_iou
from quadric_slam.ellipse import ellipse_bbox
from detector.heads import EllipseRefinerHead
from detector.model import build_model
from detector.rescoring import detections_with_inputs
from detector.weights_io import build_model_from_weights, load_weights, save_weights

from .test_model import FAST, draw_scene
from .tiny_coco import write_tiny_coco

ROOT = Path(__file__).resolve().parents[2]
NATIVE = replace(FAST, image_size=0, score_thresh=0.0, fruit_px=36.0)
SHIPPED = ROOT / "detector" / "weights" / "fruit.safetensors"


@settings(max_examples=60, deadline=None)
@given(st.floats(-0.12, 0.12), st.floats(-0.12, 0.12), st.floats(10, 30), st.floats(0.5, 0.85), st.floats(-1.57, 1.57),
       st.floats(0.85, 1.15), st.floats(0.9, 1.1), st.floats(-0.25, 0.25))
def test_the_targets_applied_as_outputs_give_back_the_gt_ellipse(dx, dy, a, ratio, theta, fa, fb, turn):
    gt = np.array([[60.0, 40.0, a, a * ratio, theta]])
    dx, dy = dx * 2.2 * a, dy * 2.2 * a  # in units of Q_l
    # the prediction: shifted, scaled and turned (the turn is undone first, so the support function
    # targets are those of axes aligned with the GT's)
    pred = np.array([[60.0 - dx, 40.0 - dy, a * fa, a * ratio * fb, theta - turn]])
    squares = np.array([[58.0, 41.0, 2.2 * a]])
    t = refinement_targets(pred, squares, gt)
    assert np.all(np.abs(t) <= MAX_CORRECTION)  # within the clamp for these moves
    assert np.isclose(t[0, 4] * CORRECTION_SCALES[4], turn, atol=1e-9)
    out = refine_ellipses(torch.tensor(pred), torch.tensor(squares), torch.tensor(t)).numpy()
    assert np.allclose(out[0, :2], gt[0, :2], atol=1e-6)
    d = np.mod(out[0, 4] - gt[0, 4] + np.pi / 2, np.pi) - np.pi / 2
    assert abs(d) < 1e-6
    if abs(turn) < 1e-9:
        assert np.allclose(out[0, 2:4], gt[0, 2:4], atol=1e-6)


def test_a_circle_target_is_its_radius_on_both_axes_and_the_code_is_in_q():
    gt = np.array([[50.0, 50.0, 12.0, 12.0, 0.0]])
    pred = np.array([[51.0, 49.0, 14.0, 10.0, 0.7]])
    squares = np.array([[50.0, 50.0, 40.0]])
    t = refinement_targets(pred, squares, gt) * np.asarray(CORRECTION_SCALES)
    assert np.allclose(t[0, :4], [-1 / 40, 1 / 40, np.log(12 / 14), np.log(12 / 10)])
    assert np.isnan(t[0, 4])  # a circle has no angle to turn to
    code = ellipse_code(torch.tensor(pred), torch.tensor(squares)).numpy()[0]
    assert np.allclose(code, [1 / 40, -1 / 40, np.log(28 / 40), np.log(20 / 40), np.cos(1.4), np.sin(1.4)])


def test_the_target_ellipse_in_q_and_the_samples_box_iou():
    gt = np.array([[52.0, 50.0, 12.0, 7.0, 0.4], [50.0, 50.0, 10.0, 10.0, 0.0]])
    pred = np.array([[50.0, 50.0, 12.0, 7.0, 0.4], [50.0, 50.0, 10.0, 10.0, 0.0]])
    squares = np.array([[49.0, 51.0, 30.0], [50.0, 50.0, 28.0]])
    code = ellipse_code(torch.tensor(pred), torch.tensor(squares))
    t = torch.tensor(refinement_targets(pred, squares, gt))
    # the target ellipse, mapped back from Q to the image, is the GT
    q = target_ellipses(code, t).numpy()
    back = np.column_stack([q[:, 0] * squares[:, 2] + squares[:, 0], q[:, 1] * squares[:, 2] + squares[:, 1],
                            q[:, 2:4] * squares[:, 2:3], q[:, 4]])
    assert np.allclose(back, gt, atol=1e-6)
    iou = sample_box_iou(code, t)
    expected = paired_box_iou(ellipse_bbox(pred), ellipse_bbox(gt))
    assert np.allclose(iou, expected) and iou[1] == 1.0 and iou[0] < 1.0
    assert np.allclose(expected, np.diag(box_iou_matrix(ellipse_bbox(pred), ellipse_bbox(gt))))


def test_outputs_are_clamped_so_an_ellipse_cannot_move_far():
    e = torch.tensor([[50.0, 50.0, 10.0, 8.0, 0.0]])
    q = torch.tensor([[50.0, 50.0, 30.0]])
    out = refine_ellipses(e, q, torch.tensor([[100.0, -100.0, 100.0, -100.0, 100.0]]))
    k = CORRECTION_SCALES
    assert torch.allclose(out[0, :2], torch.tensor([50 + MAX_CORRECTION * k[0] * 30, 50 - MAX_CORRECTION * k[1] * 30]))
    assert torch.allclose(out[0, 2] / 10.0, torch.tensor(np.exp(MAX_CORRECTION * k[2])).float())
    assert torch.isclose(out[0, 4], torch.tensor(MAX_CORRECTION * k[4]))


def test_samples_need_a_gt_ellipse_overlapping_enough():
    nan = np.full(5, np.nan)
    pred = np.array([[50, 50, 10, 10, 0.0], [150, 50, 10, 10, 0.0], [100, 100, 10, 10, 0.0]])
    squares = np.array([[50, 50, 28.0], [150, 50, 28.0], [100, 100, 28.0]])
    gt = np.array([[51, 50, 10, 10, 0.0], nan, [200, 200, 10, 10, 0.0]])  # the 2nd is box-only
    t, r = select_refinement_targets(pred, squares, gt)
    assert np.isfinite(t[0, :4]).all() and np.isnan(t[1:]).all()
    assert np.isclose(r[0], 10 / 28) and np.isnan(r[1:]).all()
    assert np.isclose(t[0, 0] * CORRECTION_SCALES[0] * 28, 1.0)
    t, r = select_refinement_targets(pred, squares, np.zeros((0, 5)))
    assert t.shape == (3, 5) and np.isnan(t).all() and np.isnan(r).all()


def _model_shifting_right() -> tuple[torch.nn.Module, np.ndarray]:
    """A random native model whose refiner moves every ellipse right by 0.05 Q_l, and an RGB scene."""
    torch.manual_seed(1)
    model = build_model(replace(NATIVE, ellipse_refiner_head=True)).eval()
    with torch.no_grad():
        model.roi_heads.refiner.corrections.bias.copy_(torch.tensor([1.0, 0.0, 0.0, 0.0, 0.0]))
    image, _ = draw_scene(2)
    return model, (image.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)


def test_a_fitted_refiner_moves_the_ellipses_only():
    model, rgb = _model_shifting_right()
    model.roi_heads.refiner, head = None, model.roi_heads.refiner
    plain = detections_with_inputs(model, rgb)
    model.roi_heads.refiner = head
    moved = detections_with_inputs(model, rgb)
    assert len(plain["scores"]) > 0
    q = plain["squares"]
    assert q.shape == (len(plain["scores"]), 3)
    shift = moved["ellipses"][:, 0] - plain["ellipses"][:, 0]
    assert torch.allclose(shift, CORRECTION_SCALES[0] * q[:, 2], atol=1e-4)
    assert torch.allclose(moved["ellipses"][:, 1:], plain["ellipses"][:, 1:], atol=1e-5)
    assert torch.equal(moved["scores"], plain["scores"]) and torch.equal(moved["boxes"], plain["boxes"])


def test_fit_learns_a_correction_that_the_features_carry():
    g = torch.Generator().manual_seed(0)
    n = 800
    t = torch.zeros(n, 5)
    t[:, 0] = torch.randn(n, generator=g)
    t[::2, 4] = float("nan")  # no angle for these: left out of the loss
    x = torch.randn(n, 8, 7, 7, generator=g) * 0.3
    x[:, 0, 3, 3] += t[:, 0]  # one feature says how far the centre is off
    code = torch.randn(n, 6, generator=g)
    head = EllipseRefinerHead(4)
    losses = fit_refiner(head, [(x.half(), code, t), (x[:50].half(), code[:50], torch.zeros(50, 5))], epochs=8, lr=3e-3)
    assert losses[-1] < 0.5 * losses[0]
    with torch.no_grad():
        o = head(x.float(), code)
    assert float(torch.corrcoef(torch.stack([o[:, 0], t[:, 0]]))[0, 1]) > 0.8


def test_fit_script_with_head_refiner_adds_the_head_and_keeps_the_rest(tmp_path):
    torch.manual_seed(0)
    shipped = load_weights(SHIPPED)  # a trained detector, so that its detections overlap the fruit
    src = tmp_path / "model.safetensors"  # ... less its own refiner
    state = {k: v for k, v in shipped.state_dict.items() if not k.startswith("roi_heads.refiner.")}
    save_weights(src, state, replace(shipped.config, ellipse_refiner_head=False), {"note": "kept"})
    ann = write_tiny_coco(tmp_path / "set", 6, seed=3)
    out = tmp_path / "fitted.safetensors"
    # a random model finds nothing to learn from: one line, nothing written
    random_src = tmp_path / "random.safetensors"
    save_weights(random_src, build_model(NATIVE).eval(), NATIVE, {})
    none = subprocess.run([sys.executable, str(ROOT / "scripts" / "fit_rescorer.py"), "--head", "refiner", "--weights",
                           str(random_src), "--train-set", str(ann), "--out", str(out), "--jitters", "1"],
                          capture_output=True, text=True, cwd=ROOT)
    assert none.returncode == 2 and "no detection overlaps a GT ellipse" in none.stderr and not out.exists()
    cmd = [sys.executable, str(ROOT / "scripts" / "fit_rescorer.py"), "--head", "refiner", "--weights", str(src),
           "--train-set", str(ann), "--out", str(out), "--epochs", "2", "--jitters", "1", "--min-iou", "0.5",
           "--cache-dir", str(tmp_path / "cache"), "--eval-set", str(ann)]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert "median centre error / radius" in r.stdout
    before, after = load_weights(src), load_weights(out)
    assert after.config == replace(before.config, ellipse_refiner_head=True)
    assert after.metadata["note"] == "kept" and after.metadata["refiner_fit"]["detections"] > 0
    assert after.metadata["refiner_fit"]["min_iou"] == 0.5
    assert all(k.startswith("roi_heads.refiner.") for k in set(after.state_dict) - set(before.state_dict))
    assert all(torch.equal(before.state_dict[k], after.state_dict[k]) for k in before.state_dict)
    image, _ = draw_scene(1)
    with torch.no_grad():
        d0 = build_model_from_weights(src)[0]([image])[0]
        d1 = build_model_from_weights(out)[0]([image])[0]
    assert torch.equal(d0["boxes"], d1["boxes"]) and torch.equal(d0["scores"], d1["scores"])
    assert not torch.allclose(d0["ellipses"], d1["ellipses"])


def test_the_tile_merge_decides_with_the_ellipse_heads_own_ellipses():
    from detector.tiling import merge_detections

    # two fruit side by side; the refined ellipses (wrongly) overlap, the head's own do not
    head = np.array([[40.0, 50.0, 10.0, 10.0, 0.0], [62.0, 50.0, 10.0, 10.0, 0.0]])
    refined = np.array([[48.0, 50.0, 10.0, 10.0, 0.0], [52.0, 50.0, 10.0, 10.0, 0.0]])
    tile = {"ellipses": refined, "head_ellipses": head, "scores": np.array([0.9, 0.8]),
            "visible_boxes": ellipse_bbox(head), "sigmas": None}
    out = merge_detections([tile], [np.zeros(2, bool)])
    assert len(out["scores"]) == 2 and np.allclose(out["ellipses"], refined) and np.allclose(out["head_ellipses"], head)
    plain = merge_detections([{k: v for k, v in tile.items() if k != "head_ellipses"}], [np.zeros(2, bool)])
    assert len(plain["scores"]) == 1  # without them the refined ellipses would be taken for one object


def test_a_refined_detector_returns_the_refined_ellipses_only():
    from detector.inference import EllipseDetector

    model, rgb = _model_shifting_right()
    refined = EllipseDetector(model, model.config, torch.device("cpu")).predict([rgb], scale=1.0)[0]
    model.roi_heads.refiner = None
    plain = EllipseDetector(model, model.config, torch.device("cpu")).predict([rgb], scale=1.0)[0]
    assert "head_ellipses" not in refined
    # the same detections (the merge decided with the head's ellipses), each moved right by 0.05 Q_l
    assert np.allclose(refined["scores"], plain["scores"])
    assert np.all(refined["ellipses"][:, 0] > plain["ellipses"][:, 0]) and np.allclose(
        refined["ellipses"][:, 1:], plain["ellipses"][:, 1:], atol=1e-4)
