"""The doubled-angle readout: its decoding, its loss masking, its closed-form fit, the model's use of
it, and the fitting script on a tiny set (only the angle of the detections may change)."""
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from detector.angle_vector import delta_theta_from_vectors, doubled_angle_vectors, fit_angle_vector, with_vector_angle
from detector.losses import angle_vector_loss
from detector.model import build_model
from detector.weights_io import build_model_from_weights, load_weights, save_weights

from .test_model import FAST, draw_scene
from .tiny_coco import write_tiny_coco

ROOT = Path(__file__).resolve().parents[2]


@settings(max_examples=60, deadline=None)
@given(st.floats(-10.0, 10.0), st.integers(-3, 3))
def test_an_axis_angle_and_its_turns_by_pi_give_one_vector_and_decode_to_the_axis(theta, turns):
    v = doubled_angle_vectors(torch.tensor([theta, theta + turns * math.pi], dtype=torch.float64))
    assert torch.allclose(v[0], v[1], atol=1e-9)
    back = math.pi * float(delta_theta_from_vectors(v[0]))
    assert -math.pi / 2 - 1e-9 < back <= math.pi / 2 + 1e-9
    d = (back - theta) % math.pi
    assert min(d, math.pi - d) < 1e-6


def test_loss_is_elongation_weighted_and_leaves_out_circles_and_unknown_angles():
    gt = torch.tensor([[0, 0, 30.0, 10.0, 0.3], [0, 0, 20.0, 20.0, 0.0], [0, 0, 30.0, 15.0, -1.0]])
    known = torch.tensor([True, False, False])  # a circle, and an object whose angle is unknown
    pred = torch.zeros(3, 2, requires_grad=True)
    loss = angle_vector_loss(pred, gt, known, num_sampled=8)
    # zero prediction: each squared error is ||v*||^2 = 1; only the first counts, weight (30-10)/(30+10)
    assert float(loss.detach()) == pytest.approx(0.5 / 8)
    loss.backward()
    assert bool(pred.grad[0].abs().sum() > 0) and bool((pred.grad[1:] == 0).all())
    exact = doubled_angle_vectors(gt[:, 4])
    assert float(angle_vector_loss(exact, gt, torch.ones(3, dtype=torch.bool), 8)) == pytest.approx(0.0, abs=1e-12)


def test_vector_angle_replaces_only_delta_theta():
    offsets = torch.randn(4, 6)
    theta = torch.tensor([0.1, -1.2, 1.5, 0.7])
    out = with_vector_angle(offsets, 3.0 * doubled_angle_vectors(theta))  # the norm does not matter
    assert torch.equal(out[:, :5], offsets[:, :5])
    assert torch.allclose(out[:, 5] * math.pi, theta, atol=1e-6)


def test_fit_recovers_the_angle_from_features_that_carry_it_and_ignores_circles():
    rng = np.random.default_rng(0)
    n = 400
    theta = rng.uniform(-math.pi / 2, math.pi / 2, n)
    a = rng.uniform(15, 30, n)
    b = a / rng.uniform(1.1, 2.0, n)
    mix = rng.normal(size=(2, 16))
    feats = np.c_[np.cos(2 * theta), np.sin(2 * theta)] @ mix + 0.01 * rng.normal(size=(n, 16))
    ells = np.c_[np.zeros((n, 2)), a, b, theta]
    # circles with arbitrary angles and misleading features must not move the fit
    circles = np.c_[np.zeros((50, 2)), np.full((50, 2), 20.0), rng.uniform(-1.5, 1.5, 50)]
    feats_all = np.r_[feats, 50.0 * rng.normal(size=(50, 16))]
    w, c = fit_angle_vector(feats_all, np.r_[ells, circles], ridge=1e-3)
    assert w.shape == (2, 16) and c.shape == (2,)
    v = feats @ w.T + c
    got = 0.5 * np.arctan2(v[:, 1], v[:, 0])
    err = np.abs((got - theta + math.pi / 2) % math.pi - math.pi / 2)
    assert np.degrees(err).max() < 2.0
    with pytest.raises(ValueError, match="no object with a defined angle"):
        fit_angle_vector(feats_all[-50:], circles)


def test_model_with_the_readout_trains_it_and_decodes_its_angle():
    torch.manual_seed(0)
    cfg = replace(FAST, angle_vector_head=True, score_thresh=0.0)
    model = build_model(cfg).train()
    image, target = draw_scene(0)
    losses = model([image], [target])
    assert "loss_angle_vector" in losses and float(losses["loss_angle_vector"].detach()) > 0
    sum(losses.values()).backward()
    assert bool(model.roi_heads.ellipse_head.angle_vector.weight.grad.abs().sum() > 0)
    circles = dict(target, ellipses=target["ellipses"].clone())
    circles["ellipses"][:, 3] = circles["ellipses"][:, 2]  # a == b: no angle, so no angle-vector loss
    circles["angle_known"] = torch.zeros(len(circles["boxes"]), dtype=torch.bool)
    assert float(model([image], [circles])["loss_angle_vector"]) == 0.0
    # eval: a readout that always says "vertical" makes every decoded ellipse vertical
    model.eval()
    with torch.no_grad():
        model.roi_heads.ellipse_head.angle_vector.weight.zero_()
        model.roi_heads.ellipse_head.angle_vector.bias.copy_(torch.tensor([-1.0, 0.0]))  # 2 Theta = pi
        det = model([image])[0]
    assert len(det["ellipses"]) > 0
    e = det["ellipses"]
    # Theta = pi/2 for the a-slot axis: after normalisation the major axis is vertical, or, where the
    # decoded a < b swapped the axes, horizontal
    off_vertical = torch.remainder(e[:, 4] - math.pi / 2 + 1e-4, math.pi) - 1e-4  # axis angle to vertical, mod pi
    assert bool(((off_vertical.abs() < 1e-4) | ((off_vertical - math.pi / 2).abs() < 1e-4)).all())


def test_fit_script_adds_the_readout_and_changes_only_the_angle(tmp_path):
    torch.manual_seed(0)
    cfg = replace(FAST, score_thresh=0.0, fruit_px=36.0)
    src = tmp_path / "model.safetensors"
    save_weights(src, build_model(cfg).eval(), cfg, {"note": "kept"})
    ann = write_tiny_coco(tmp_path / "set", 6, seed=3)
    out = tmp_path / "fitted.safetensors"
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "fit_angle_vector.py"), "--weights", str(src),
                        "--train-set", str(ann), "--out", str(out)], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    before, after = load_weights(src), load_weights(out)
    assert after.config == replace(before.config, angle_vector_head=True)
    assert after.metadata["note"] == "kept" and after.metadata["angle_vector_fit"]["objects"] > 0
    new = set(after.state_dict) - set(before.state_dict)
    assert new == {"roi_heads.ellipse_head.angle_vector.weight", "roi_heads.ellipse_head.angle_vector.bias"}
    assert all(torch.equal(before.state_dict[k], after.state_dict[k]) for k in before.state_dict)
    image, _ = draw_scene(1)
    with torch.no_grad():
        d0 = build_model_from_weights(src)[0]([image])[0]
        d1 = build_model_from_weights(out)[0]([image])[0]
    assert torch.equal(d0["scores"], d1["scores"]) and torch.equal(d0["boxes"], d1["boxes"])
    centre = d0["ellipses"][:, :2]
    assert torch.allclose(centre, d1["ellipses"][:, :2])
    assert torch.allclose(d0["ellipses"][:, 2:4], d1["ellipses"][:, 2:4])
    # refitting the fitted model (f_e does not depend on the readout) gives the same readout
    refit = tmp_path / "refit.safetensors"
    again = subprocess.run([sys.executable, str(ROOT / "scripts" / "fit_angle_vector.py"), "--weights", str(out),
                            "--train-set", str(ann), "--out", str(refit)], capture_output=True, text=True, cwd=ROOT)
    assert again.returncode == 0, again.stderr
    assert all(torch.equal(v, load_weights(refit).state_dict[k]) for k, v in after.state_dict.items())
    # a set with no usable object is one line naming the file, and nothing is written
    empty = write_tiny_coco(tmp_path / "empty", 0, empty_images=2)
    bad = subprocess.run([sys.executable, str(ROOT / "scripts" / "fit_angle_vector.py"), "--weights", str(src),
                          "--train-set", str(empty), "--out", str(tmp_path / "none.safetensors")],
                         capture_output=True, text=True, cwd=ROOT)
    assert bad.returncode == 2 and str(empty) in bad.stderr and "Traceback" not in bad.stderr
    assert not (tmp_path / "none.safetensors").exists()
