"""The second-stage re-scorer: its labels, its neutral start, its fit, the model's use of it and the
fitting script on a tiny set (only the scores of the detections may change)."""
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from detector.heads import RescoringHead
from detector.model import build_model
from detector.rescoring import RescoringSamples, detections_with_inputs, fit_rescorer, label_detections
from detector.set_weights import set_row_weights
from detector.weights_io import build_model_from_weights, load_weights, save_weights

from .test_model import FAST, draw_scene
from .tiny_coco import write_tiny_coco

ROOT = Path(__file__).resolve().parents[2]
NATIVE = replace(FAST, image_size=0, score_thresh=0.0, fruit_px=36.0)


def test_labels_match_whole_ellipses_by_their_box_and_box_only_objects_by_the_visible_box():
    nan = np.full(5, np.nan)
    gt_e = np.array([[50, 50, 20, 20, 0.0], nan])
    gt_b = np.array([[40, 40, 60, 60], [100, 100, 140, 120.0]])  # the first's visible box is its upper part
    pred_e = np.array([[50, 50, 20, 20, 0.0],  # the whole circle: matches GT 0 (its box is the circle's)
                       [51, 50, 20, 20, 0.0],  # a duplicate of it, lower score: a false positive
                       [120, 110, 40, 40, 0.0],  # ellipse far too big for GT 1, but its visible box fits
                       [50, 50, 8, 8, 0.0]])  # only the visible part: its box misses the whole circle's
    pred_b = np.array([[40, 40, 60, 60], [40, 40, 60, 60], [100, 100, 140, 120], [0, 0, 5, 5.0]])
    scores = np.array([0.9, 0.8, 0.7, 0.95])
    assert label_detections(scores, pred_e, pred_b, gt_e, gt_b).tolist() == [True, False, True, False]
    assert label_detections(np.zeros(0), np.zeros((0, 5)), np.zeros((0, 4)), gt_e, gt_b).tolist() == []
    assert label_detections(scores, pred_e, pred_b, np.zeros((0, 5)), np.zeros((0, 4))).tolist() == [False] * 4


@pytest.mark.parametrize("switch, prefix, atol", [("rescoring_head", "roi_heads.rescorer.", 1e-6),
                                                  ("ellipse_refiner_head", "roi_heads.refiner.", 1e-5)])
def test_an_unfitted_second_stage_head_leaves_every_detection_as_it_was(switch, prefix, atol):
    """The re-scorer and the ellipse refiner (detector.ellipse_refinement) both start neutral."""
    torch.manual_seed(0)
    base = build_model(NATIVE).eval()
    with_head = build_model(replace(NATIVE, **{switch: True})).eval()
    missing = with_head.load_state_dict(base.state_dict(), strict=False).missing_keys
    assert missing and all(k.startswith(prefix) for k in missing)
    image, _ = draw_scene(0)
    with torch.no_grad():
        d0, d1 = base([image])[0], with_head([image])[0]
    assert len(d0["scores"]) > 0
    for k in ("scores", "boxes", "ellipses"):
        assert torch.allclose(d0[k], d1[k], atol=atol), k


def test_a_fitted_rescorer_changes_scores_only_and_records_its_inputs():
    torch.manual_seed(1)
    model = build_model(replace(NATIVE, rescoring_head=True)).eval()
    with torch.no_grad():
        model.roi_heads.rescorer.delta.bias.fill_(1.5)  # every logit up by 1.5
    image, _ = draw_scene(2)
    rgb = (image.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    model.roi_heads.rescorer, head = None, model.roi_heads.rescorer
    plain = detections_with_inputs(model, rgb)
    model.roi_heads.rescorer = head
    raised = detections_with_inputs(model, rgb)
    assert not model.roi_heads.record_rescoring_inputs  # switched off again
    assert len(plain["scores"]) > 0
    x = plain["rescoring_inputs"]
    assert x.shape == (len(plain["scores"]), 2 * NATIVE.fpn_channels, 7, 7)
    assert torch.allclose(torch.sigmoid(plain["base_logits"]), plain["scores"], atol=1e-6)
    assert torch.allclose(raised["scores"], torch.sigmoid(plain["base_logits"] + 1.5), atol=1e-5)
    assert torch.equal(raised["boxes"], plain["boxes"]) and torch.equal(raised["ellipses"], plain["ellipses"])


def test_each_set_carries_its_share_of_the_total_row_weight_whatever_its_size():
    w = set_row_weights([30, 10])
    assert w.shape == (40,) and float(w.mean()) == pytest.approx(1.0)
    assert float(w[:30].sum()) == pytest.approx(20.0) and float(w[30:].sum()) == pytest.approx(20.0)
    w = set_row_weights([30, 10], [3.0, 1.0])
    assert float(w[:30].sum()) == pytest.approx(30.0) and float(w[30:].sum()) == pytest.approx(10.0)
    for bad in ([1.0], [1.0, 0.0], [1.0, -2.0]):
        with pytest.raises(ValueError, match="2 positive numbers"):
            set_row_weights([30, 10], bad)


def test_set_weights_decide_between_two_sets_that_disagree():
    g = torch.Generator().manual_seed(0)

    def samples(sign: float) -> RescoringSamples:
        labels = torch.rand(400, generator=g) < 0.5
        x = torch.randn(400, 8, 7, 7, generator=g)
        x[:, 0] += sign * (2.0 * labels[:, None, None].float() - 1.0)
        return RescoringSamples(x.half(), torch.zeros(400), labels, int(labels.sum()))

    a, b = samples(1.0), samples(-1.0)  # channel 0 high: true in a, false in b
    probe = torch.zeros(2, 8, 7, 7)
    probe[0, 0], probe[1, 0] = 1.0, -1.0
    for weights, sign in (([4.0, 1.0], 1.0), ([1.0, 4.0], -1.0)):
        torch.manual_seed(0)
        head = RescoringHead(4)
        fit_rescorer(head, [a, b], epochs=4, lr=3e-3, set_weights=weights)
        with torch.no_grad():
            d = head(probe)
        assert sign * float(d[0] - d[1]) > 0.5, weights


def test_fit_learns_a_correction_that_the_features_carry_and_weighs_sets_equally():
    g = torch.Generator().manual_seed(0)

    def samples(n: int, informative: bool) -> RescoringSamples:
        labels = torch.rand(n, generator=g) < 0.4
        x = torch.randn(n, 8, 7, 7, generator=g)
        if informative:
            x[:, 0] += 2.0 * labels[:, None, None].float() - 1.0  # channel 0 says which are true
        return RescoringSamples(x.half(), torch.zeros(n), labels, int(labels.sum()))

    good = samples(600, True)
    head = RescoringHead(4)
    losses = fit_rescorer(head, [good, samples(60, False)], epochs=6, lr=3e-3)
    assert losses[-1] < losses[0]
    with torch.no_grad():
        p = torch.sigmoid(head(good.inputs.float()))
    auc = (p[good.labels][:, None] > p[~good.labels][None, :]).float().mean()
    assert float(auc) > 0.95
    with pytest.raises(ValueError, match="set_weights"):
        fit_rescorer(RescoringHead(4), [good], set_weights=[1.0, 2.0])


def test_the_rescorer_learns_from_the_refined_ellipses_the_refiner_from_the_heads_own(tmp_path):
    torch.manual_seed(0)
    config = replace(NATIVE, ellipse_refiner_head=True)
    model = build_model(config).eval()
    with torch.no_grad():  # every centre 3 x 0.05 Q_l to the right (the correction's clamp)
        model.roi_heads.refiner.corrections.bias.copy_(torch.tensor([5.0, 0.0, 0.0, 0.0, 0.0]))
    src = tmp_path / "model.safetensors"
    save_weights(src, model, config, {})
    ann = write_tiny_coco(tmp_path / "set", 3, seed=3)
    cache = tmp_path / "cache"
    cmd = [sys.executable, str(ROOT / "scripts" / "fit_rescorer.py"), "--weights", str(src), "--train-set",
           f"{ann}@1", "--cache-dir", str(cache), "--collect-only"]
    samples = {}
    for head in ("refiner", "rescorer"):
        before = set(cache.glob("*.pt"))
        r = subprocess.run(cmd + ["--head", head], capture_output=True, text=True, cwd=ROOT)
        assert r.returncode == 0, r.stderr
        (new,) = set(cache.glob("*.pt")) - before  # a cache file of its own
        samples[head] = RescoringSamples(**torch.load(new))
    own, refined = samples["refiner"], samples["rescorer"]
    assert len(own.labels) > 0 and torch.equal(own.base_logits, refined.base_logits)  # the same detections
    assert torch.allclose(refined.codes[:, 0] - own.codes[:, 0], torch.full((len(own.labels),), 0.15), atol=1e-3)
    assert torch.allclose(refined.codes[:, 1:], own.codes[:, 1:], atol=1e-4)


def test_fit_script_adds_the_head_and_changes_only_the_scores(tmp_path):
    torch.manual_seed(0)
    src = tmp_path / "model.safetensors"
    save_weights(src, build_model(NATIVE).eval(), NATIVE, {"note": "kept"})
    ann = write_tiny_coco(tmp_path / "set", 6, seed=3)
    out = tmp_path / "fitted.safetensors"
    cmd = [sys.executable, str(ROOT / "scripts" / "fit_rescorer.py"), "--weights", str(src), "--train-set", str(ann),
           "--out", str(out), "--epochs", "2", "--cache-dir", str(tmp_path / "cache"), "--eval-set", str(ann)]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert "before: AP50" in r.stdout and "after: AP50" in r.stdout
    before, after = load_weights(src), load_weights(out)
    assert after.config == replace(before.config, rescoring_head=True)
    assert after.metadata["note"] == "kept" and after.metadata["rescorer_fit"]["detections"] > 0
    assert all(k.startswith("roi_heads.rescorer.") for k in set(after.state_dict) - set(before.state_dict))
    assert all(torch.equal(before.state_dict[k], after.state_dict[k]) for k in before.state_dict)
    # one file per jitter (1, 0 and 3); the eval set, the same file at jitter 1, reuses the first
    assert len(list((tmp_path / "cache").glob("*.pt"))) == 3
    image, _ = draw_scene(1)
    with torch.no_grad():
        d0 = build_model_from_weights(src)[0]([image])[0]
        d1 = build_model_from_weights(out)[0]([image])[0]
    assert torch.equal(d0["boxes"], d1["boxes"]) and torch.allclose(d0["ellipses"], d1["ellipses"])
    assert not torch.allclose(d0["scores"], d1["scores"])
    # a set at jitter 1 only (ANNOTATIONS@JITTERS), from the same cache: the first of its files
    one_out = tmp_path / "one_jitter.safetensors"
    one_cmd = [sys.executable, str(ROOT / "scripts" / "fit_rescorer.py"), "--weights", str(src),
               "--train-set", f"{ann}@1", "--out", str(one_out), "--epochs", "2",
               "--cache-dir", str(tmp_path / "cache")]
    r = subprocess.run(one_cmd, capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    one = load_weights(one_out).metadata["rescorer_fit"]
    assert 0 < one["detections"] < after.metadata["rescorer_fit"]["detections"] and one["set_weights"] == [1.0]
    assert len(list((tmp_path / "cache").glob("*.pt"))) == 3
    # bad jitters or set weights: one line naming the option, nothing written
    for option, value in (("--jitters", "1,x"), ("--set-weights", "1,2")):
        bad = subprocess.run(cmd[:-4] + [option, value], capture_output=True, text=True, cwd=ROOT)
        assert bad.returncode == 2 and option in bad.stderr and "Traceback" not in bad.stderr
