"""Weights I/O (safetensors + JSON), the inference API and the detect/evaluate commands' error handling."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from detector.__main__ import main as detector_main
from detector.config import ModelConfig
from detector.inference import EllipseDetector
from detector.model import build_model
from detector.weights_io import config_path_for, load_weights, save_weights
from quadric_slam.errors import InputError
from tests.detector.tiny_coco import SIZE, random_ellipses, render_scene

FAST = ModelConfig(rpn_pre_nms_top_n_test=100, rpn_post_nms_top_n_test=50, score_thresh=0.0, predict_sigma=True)


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    """Random-init weights (score_thresh 0: every image gets detections)."""
    torch.manual_seed(0)
    model = build_model(FAST).eval()
    path = tmp_path_factory.mktemp("w") / "m.safetensors"
    save_weights(path, model, FAST, {"note": "test"})
    return path, model


@pytest.fixture(scope="module")
def images():
    rng = np.random.default_rng(1)
    return [render_scene(rng, random_ellipses(rng, 2))[0] for _ in range(3)]


def test_round_trip_gives_identical_predictions(weights, images):
    path, model = weights
    assert config_path_for(path).is_file()
    meta = json.loads(config_path_for(path).read_text())
    assert meta["model"] == FAST.to_dict() and meta["metadata"] == {"note": "test"}
    det = EllipseDetector.load(path, "cpu")
    assert det.config == FAST
    ref = EllipseDetector(model, FAST, torch.device("cpu"))
    a, b = det.predict(images, batch_size=2), ref.predict(images, batch_size=8)
    assert len(a) == 3
    for pa, pb in zip(a, b):
        assert pa["ellipses"].shape[1] == 5 and pa["visible_boxes"].shape[1] == 4 and pa["sigmas"].shape[1] == 5
        for k in ("ellipses", "scores", "visible_boxes", "sigmas"):
            np.testing.assert_allclose(pa[k], pb[k], atol=1e-5)
        assert np.all(np.diff(pa["scores"]) <= 0)


def test_resized_input_maps_back_exactly(weights, images):
    """A 2x image gives the 1x predictions mapped by u = 2 u' + 0.5 (pixel centres at integers)."""
    import cv2

    det = EllipseDetector.load(weights[0], "cpu")
    small = images[0]
    big = cv2.resize(small, (2 * SIZE, 2 * SIZE), interpolation=cv2.INTER_LINEAR)
    p_small = det.predict([small])[0]
    # the detector resizes big back to 128 with INTER_AREA: the same pixels as `small` up to rounding
    p_big = det.predict([big])[0]
    resized = cv2.resize(big, (SIZE, SIZE), interpolation=cv2.INTER_AREA)
    p_ref = det.predict([resized])[0]
    n = min(len(p_ref["scores"]), 5)
    np.testing.assert_allclose(p_big["ellipses"][:n, :2], 2 * p_ref["ellipses"][:n, :2] + 0.5, atol=1e-3)
    np.testing.assert_allclose(p_big["ellipses"][:n, 2:4], 2 * p_ref["ellipses"][:n, 2:4], atol=1e-3)
    np.testing.assert_allclose(p_big["ellipses"][:n, 4], p_ref["ellipses"][:n, 4], atol=1e-5)
    np.testing.assert_allclose(p_big["visible_boxes"][:n], 2 * p_ref["visible_boxes"][:n] + 0.5, atol=1e-3)
    np.testing.assert_allclose(p_big["sigmas"][:n, :4], 2 * p_ref["sigmas"][:n, :4], rtol=1e-4, atol=1e-6)
    assert len(p_small["scores"]) > 0
    thresh = float(np.median(p_small["scores"]))
    assert np.all(det.predict([small], score_thresh=thresh)[0]["scores"] >= thresh)


def test_bad_images_are_refused(weights):
    det = EllipseDetector.load(weights[0], "cpu")
    with pytest.raises(ValueError, match=r"images\[0\]: expected an \(H, W, 3\) uint8"):
        det.predict([np.zeros((10, 10), np.uint8)])
    with pytest.raises(ValueError, match="uint8"):
        det.predict([np.zeros((10, 10, 3), np.float32)])


def _copy(src, dst_dir, name="w.safetensors"):
    dst = dst_dir / name
    dst.write_bytes(src.read_bytes())
    config_path_for(dst).write_text(config_path_for(src).read_text())
    return dst


@pytest.mark.parametrize("corrupt, match", [
    (lambda p: p.unlink(), "no such weights file"),
    (lambda p: p.write_bytes(b"\x80\x04 this is a pickle, not safetensors"), "not a readable safetensors file"),
    (lambda p: p.write_bytes(p.read_bytes()[:5000]), "not a readable safetensors file"),
    (lambda p: config_path_for(p).unlink(), r"w\.json: missing"),
    (lambda p: config_path_for(p).write_text("{oops"), r"w\.json: not valid JSON"),
    (lambda p: config_path_for(p).write_text(json.dumps({"format": "other"})), r"w\.json: format"),
    (lambda p: config_path_for(p).write_text(json.dumps(
        {"format": "ellipse-rcnn-weights", "version": 1, "model": {"no_such_field": 1}})), r"w\.json: model: unknown"),
    (lambda p: config_path_for(p).write_text(json.dumps(
        {"format": "ellipse-rcnn-weights", "version": 1, "model": {**FAST.to_dict(), "fpn_channels": 32}})),
     r"w\.safetensors: tensors: do not match .*wrong shapes"),
    (lambda p: config_path_for(p).write_text(json.dumps(
        {"format": "ellipse-rcnn-weights", "version": 1, "model": {**FAST.to_dict(), "predict_sigma": False}})),
     r"tensors: do not match .*unexpected"),
])
def test_corrupt_weights_raise_input_error_and_exit_2(weights, tmp_path, capsys, corrupt, match):
    path = _copy(weights[0], tmp_path)
    corrupt(path)
    with pytest.raises(InputError, match=match):
        EllipseDetector.load(path, "cpu")
    img_dir = tmp_path / "imgs"
    img_dir.mkdir()
    import cv2

    cv2.imwrite(str(img_dir / "a.png"), np.zeros((SIZE, SIZE, 3), np.uint8))
    rc = detector_main(["detect", "--images", str(img_dir), "--weights", str(path), "--out", str(tmp_path / "d.json")])
    err = capsys.readouterr().err
    assert rc == 2 and "error:" in err and "Traceback" not in err and "w." in err
    assert not (tmp_path / "d.json").exists()


def test_non_finite_tensors_are_refused(weights, tmp_path):
    from safetensors.torch import load_file, save_file

    path = _copy(weights[0], tmp_path)
    state = load_file(str(path))
    key = next(k for k, v in state.items() if v.is_floating_point())
    state[key] = state[key].clone()
    state[key].view(-1)[0] = float("nan")
    save_file(state, str(path))
    with pytest.raises(InputError, match="non-finite"):
        load_weights(path)


def test_detect_writes_detections_json(weights, images, tmp_path):
    import cv2

    img_dir = tmp_path / "views"
    img_dir.mkdir()
    for k, im in enumerate(images):
        cv2.imwrite(str(img_dir / f"view_{k:03d}.png"), cv2.cvtColor(im, cv2.COLOR_RGB2BGR))
    (img_dir / "notes.txt").write_text("not an image")
    out = tmp_path / "dets.json"
    assert detector_main(["detect", "--images", str(img_dir), "--weights", str(weights[0]), "--out", str(out),
                          "--device", "cpu"]) == 0
    from quadric_slam.scene_io import load_detections

    dets = load_detections(out)
    assert list(dets) == ["view_000.png", "view_001.png", "view_002.png"]
    direct = EllipseDetector.load(weights[0], "cpu").predict(images)
    for name, p in zip(dets, direct):
        assert len(dets[name]) == len(p["scores"])
        np.testing.assert_allclose([d.ellipse for d in dets[name]][:3], p["ellipses"][:3], atol=1e-6)
        assert dets[name][0].sigma is not None and dets[name][0].visible_box is not None
    assert detector_main(["detect", "--images", str(tmp_path / "none"), "--weights", str(weights[0]),
                          "--out", str(out)]) == 2


def test_fp16_export_halves_the_file_and_loads_as_float32(weights, tmp_path, capsys):
    path, model = weights
    out = tmp_path / "half.safetensors"
    assert detector_main(["export", "--weights", str(path), "--out", str(out), "--fp16"]) == 0
    assert out.stat().st_size < 0.55 * path.stat().st_size
    half = load_weights(out)
    assert half.config == FAST and half.metadata["dtype"] == "float16" and half.metadata["note"] == "test"
    det = EllipseDetector.load(out, "cpu")
    for k, v in det.model.state_dict().items():
        ref = model.state_dict()[k]
        assert v.dtype == ref.dtype  # cast back to the model's dtype
        if v.is_floating_point():
            assert torch.equal(v, ref.to(torch.float16).to(ref.dtype))
    assert detector_main(["export", "--weights", str(tmp_path / "none.safetensors"), "--out", str(out)]) == 2
    assert "no such weights file" in capsys.readouterr().err
