"""The refinement from the input image's pixels: its crops, corrections and loss, its fit, when the
detector runs it, its weights and the fitting script."""
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from detector.ellipse_coder import normalize_ellipses
from detector.heads import PixelRefinerHead
from detector.inference import EllipseDetector
from detector.pixel_refinement import (CROP_EXTENT, CROP_PX, MAX_WORKING_SCALE, PixelRefinerSamples, absolute_ellipses,
                                       applies_at, apply_corrections, crop_frames, ellipse_pair_loss, extract_crops,
                                       fit_pixel_refiner, image_pyramid, refine_with_pixels, relative_ellipses,
                                       sample_batch)
from detector.weights_io import build_model_from_weights, load_weights, save_weights

from .test_ellipse_refinement import SHIPPED
from .tiny_coco import write_tiny_coco

ROOT = Path(__file__).resolve().parents[2]


def painted(ellipses: np.ndarray, size: tuple[int, int] = (480, 640)) -> np.ndarray:
    """A dark RGB image with each ellipse filled in white (OpenCV, pixel centres at integers)."""
    img = np.full(size + (3,), 30, np.uint8)
    for cx, cy, a, b, t in ellipses:
        cv2.ellipse(img, ((float(cx), float(cy)), (2 * float(a), 2 * float(b)), float(np.degrees(t))), (255, 255, 255),
                    -1, lineType=cv2.LINE_AA)
    return img


def test_a_crop_is_centred_on_the_ellipse_and_spans_its_extent():
    e = np.array([[300.0, 200.0, 60.0, 30.0, 0.0]])
    frames = crop_frames(e)
    assert np.allclose(frames, [[300.0, 200.0, CROP_EXTENT * 120.0]])
    crop = extract_crops(painted(e), frames)[0, :, :, 0].astype(float)
    mid = (CROP_PX - 1) / 2.0
    ys, xs = np.nonzero(crop > 128)
    # the ellipse fills 1 / CROP_EXTENT of the crop's width, centred; half as much of its height
    assert abs(xs.mean() - mid) < 0.3 and abs(ys.mean() - mid) < 0.3
    assert abs((xs.max() - xs.min() + 1) - CROP_PX / CROP_EXTENT) <= 2
    assert abs((ys.max() - ys.min() + 1) - CROP_PX / CROP_EXTENT / 2) <= 2


def test_a_large_object_is_cropped_through_the_pyramid_like_an_area_resize():
    e = np.array([[640.0, 480.0, 300.0, 200.0, 0.4]])  # a 900 px crop: 9.4x down to 96 px
    img = painted(e, (960, 1280))
    img[::2] = 30  # stripes that a plain bilinear sample would alias
    frames = crop_frames(e)
    crop = extract_crops(img, frames)[0].astype(float)
    cx, cy, side = frames[0]
    x0, y0 = int(round(cx - side / 2)), int(round(cy - side / 2))
    region = img[y0:y0 + int(round(side)), x0:x0 + int(round(side))]
    area = cv2.resize(region, (CROP_PX, CROP_PX), interpolation=cv2.INTER_AREA).astype(float)
    assert np.abs(crop - area).mean() < 6.0
    assert len(image_pyramid(img, CROP_PX / side)) == 4  # levels 1, 1/2, 1/4 and 1/8 (from 1/8: 0.85x)


def test_a_crop_outside_the_image_is_zero():
    crop = extract_crops(painted(np.zeros((0, 5))), np.array([[-500.0, -500.0, 40.0]]))
    assert crop.shape == (1, CROP_PX, CROP_PX, 3) and not crop.any()


@settings(max_examples=50, deadline=None)
@given(st.floats(-200, 200), st.floats(-200, 200), st.floats(5, 80), st.floats(0.3, 1.0), st.floats(-1.5, 1.5),
       st.floats(20, 400))
def test_relative_and_absolute_ellipses_are_inverse(cx, cy, a, ratio, theta, side):
    e = np.array([[cx, cy, a, a * ratio, theta]])
    frames = np.array([[cx + 3.0, cy - 2.0, side]])
    back = absolute_ellipses(relative_ellipses(e, frames), frames).numpy()
    assert np.allclose(back, e, rtol=1e-5, atol=1e-4)


@settings(max_examples=50, deadline=None)
@given(st.floats(0.1, 0.4), st.floats(0.3, 1.0), st.floats(-1.5, 1.5), st.floats(-0.2, 0.2))
def test_zero_outputs_leave_the_ellipse_and_the_doubled_angle_turns_it(a, ratio, theta, turn):
    rel = torch.tensor([[0.0, 0.0, a, a * ratio, theta]], dtype=torch.float64)
    same = normalize_ellipses(apply_corrections(rel, torch.zeros(1, 6)))
    assert torch.allclose(same, normalize_ellipses(rel), atol=1e-9)
    # a shift of the doubled-angle vector along its normal turns the axes, by atan(|shift|) / 2
    k = np.tan(2 * turn) / 0.25
    o = torch.tensor([[0, 0, 0, 0, -np.sin(2 * theta) * k, np.cos(2 * theta) * k]], dtype=torch.float64)
    turned = apply_corrections(rel, o, clamp=False)
    d = np.mod(float(turned[0, 4]) - theta - turn + np.pi / 2, np.pi) - np.pi / 2
    assert abs(d) < 1e-7


def test_the_loss_is_zero_at_the_gt_ignores_a_circles_angle_and_grows_with_elongation():
    gt = torch.tensor([[0.0, 0.0, 0.3, 0.2, 0.5]], dtype=torch.float64)
    assert float(ellipse_pair_loss(gt, gt)) < 1e-12
    swapped = torch.tensor([[0.0, 0.0, 0.2, 0.3, 0.5 + np.pi / 2]], dtype=torch.float64)
    assert float(ellipse_pair_loss(swapped, gt)) < 1e-12  # the same ellipse written the other way
    circle = torch.tensor([[0.0, 0.0, 0.25, 0.25, 0.0]], dtype=torch.float64)
    assert float(ellipse_pair_loss(circle + torch.tensor([0, 0, 0, 0, 1.0]), circle)) < 1e-12

    def turned_loss(b: float) -> float:
        g = torch.tensor([[0.0, 0.0, 0.3, b, 0.0]], dtype=torch.float64)
        return float(ellipse_pair_loss(g + torch.tensor([0, 0, 0, 0, 0.3]), g))

    assert turned_loss(0.29) < turned_loss(0.25) < turned_loss(0.15)
    off = torch.tensor([[0.02, 0.0, 0.3, 0.2, 0.5]], dtype=torch.float64)
    assert float(ellipse_pair_loss(off, gt)) > 0


def test_it_runs_only_on_images_detected_at_a_reduced_scale():
    assert applies_at(MAX_WORKING_SCALE) and applies_at(0.2)
    assert not applies_at(MAX_WORKING_SCALE + 0.01) and not applies_at(1.0) and not applies_at(float("nan"))


def test_an_unfitted_head_changes_nothing():
    e = np.array([[300.0, 200.0, 60.0, 30.0, 0.3], [100.0, 120.0, 20.0, 19.0, -1.2]])
    out = refine_with_pixels(PixelRefinerHead().eval(), painted(e), e)
    assert np.allclose(out, e, atol=1e-4)


def _random_head(seed: int) -> PixelRefinerHead:
    """A head whose output layer is not zero (an unfitted head changes nothing)."""
    torch.manual_seed(seed)
    head = PixelRefinerHead()
    for p in head.parameters():
        p.data.normal_(0.0, 0.05)
    return head.eval()


def test_the_mirror_averaged_refinement_commutes_with_mirroring_the_image():
    # by construction the two passes swap roles in a mirrored image, for any head (width a power of 2,
    # so that the pyramid of the mirrored image is the mirrored pyramid)
    e = np.array([[300.0, 200.0, 90.0, 40.0, 0.4], [120.0, 260.0, 50.0, 45.0, -1.0]])
    img = painted(e, (512, 512))
    img[:, 256:] = img[:, 256:] // 2  # not symmetric itself
    head = _random_head(0)
    mirror = np.array([-1.0, 1.0, 1.0, 1.0, -1.0])
    flipped = e * mirror + np.array([511.0, 0, 0, 0, 0])
    out = refine_with_pixels(head, img, e)
    out_f = refine_with_pixels(head, np.ascontiguousarray(img[:, ::-1]), flipped)
    back = out_f * mirror + np.array([511.0, 0, 0, 0, 0])
    one_pass = refine_with_pixels(head, img, e, mirror=False)
    assert not np.allclose(one_pass, out, atol=1e-3)  # the second pass counts
    assert np.allclose(back[:, :4], out[:, :4], atol=1e-3)
    assert np.allclose(np.cos(2 * back[:, 4]), np.cos(2 * out[:, 4]), atol=1e-4)
    assert np.allclose(np.sin(2 * back[:, 4]), np.sin(2 * out[:, 4]), atol=1e-4)
    # one pass alone has no such symmetry for a random head
    one_f = refine_with_pixels(head, np.ascontiguousarray(img[:, ::-1]), flipped, mirror=False)
    assert not np.allclose(one_f * mirror + np.array([511.0, 0, 0, 0, 0]), one_pass, atol=1e-3)


def _samples(n: int, seed: int) -> PixelRefinerSamples:
    """Painted ellipses whose 'detections' are turned by up to 25 deg and shifted."""
    g = np.random.default_rng(seed)
    gts, preds, pyramids, index = [], [], [], []
    for k in range(n):
        gt = np.array([[g.uniform(150, 490), g.uniform(150, 330), g.uniform(50, 80), 0, g.uniform(-1.5, 1.5)]])
        gt[0, 3] = gt[0, 2] * g.uniform(0.45, 0.7)
        pred = gt.copy()
        pred[0, 4] += g.uniform(-0.45, 0.45)
        pred[0, :2] += g.normal(0, 5, 2)
        pyramids.append(image_pyramid(painted(gt), 0.5))
        gts.append(gt)
        preds.append(pred)
        index.append(k)
    return PixelRefinerSamples(pyramids, np.array(index), np.concatenate(preds), np.concatenate(gts), np.full(n, 0.3))


def test_a_mirrored_sample_mirrors_its_crop_and_both_ellipses():
    s = _samples(2, 0)
    x, code, rel, gt = sample_batch(s, np.array([0, 1]))
    xf, codef, relf, gtf = sample_batch(s, np.array([0, 1]), flip=np.array([True, False]))
    assert torch.equal(xf[0], x[0].flip(-1)) and torch.equal(xf[1], x[1])
    assert torch.allclose(gtf[0], gt[0] * torch.tensor([-1.0, 1, 1, 1, -1]))
    assert torch.allclose(codef[0, [0, 1, 3]], code[0, [0, 1, 3]]) and torch.isclose(codef[0, 2], -code[0, 2])


def test_fit_learns_to_turn_the_axes_onto_the_painted_ellipse():
    torch.manual_seed(0)
    train, val = _samples(64, 1), _samples(16, 2)
    head = PixelRefinerHead()
    losses = fit_pixel_refiner(head, [train], epochs=45, lr=3e-3, batch_size=16, seed=0, log=lambda m: None)
    assert losses[-1] < 0.7 * losses[0]

    def mean_angle_error(pred: np.ndarray) -> float:
        return float(np.degrees(np.abs(np.mod(pred[:, 4] - val.gt[:, 4] + np.pi / 2, np.pi) - np.pi / 2)).mean())

    after = np.concatenate([refine_with_pixels(head, p[0], val.ellipses[k:k + 1]) for k, p in enumerate(val.pyramids)])
    assert mean_angle_error(after) < 0.7 * mean_angle_error(val.ellipses)


def _without_pixel_refiner(tmp_path: Path) -> Path:
    """The shipped detector less its own pixel refiner, written to ``tmp_path``."""
    shipped = load_weights(SHIPPED)
    path = tmp_path / "plain.safetensors"
    state = {k: v for k, v in shipped.state_dict.items() if not k.startswith("pixel_refiner.")}
    save_weights(path, state, replace(shipped.config, pixel_refiner_head=False), {"note": "kept"})
    return path


def _with_pixel_refiner(tmp_path: Path, grow: float) -> tuple[EllipseDetector, EllipseDetector]:
    """The shipped detector with a pixel refiner that enlarges both axes of every ellipse by
    ``exp(0.1 grow)`` (the same in the mirrored pass), and the same detector without one."""
    plain_path = _without_pixel_refiner(tmp_path)
    plain_w = load_weights(plain_path)
    path = tmp_path / "pix.safetensors"
    head = PixelRefinerHead()
    with torch.no_grad():
        head.corrections.bias[2:4] = grow
    state = {**plain_w.state_dict, **{f"pixel_refiner.{k}": v for k, v in head.state_dict().items()}}
    save_weights(path, state, replace(plain_w.config, pixel_refiner_head=True), plain_w.metadata)
    model, config, meta = build_model_from_weights(path)
    plain, pconfig, pmeta = build_model_from_weights(plain_path)
    return (EllipseDetector(model, config, torch.device("cpu"), meta),
            EllipseDetector(plain, pconfig, torch.device("cpu"), pmeta))


def test_the_detector_refines_from_pixels_only_at_a_reduced_working_scale(tmp_path):
    fitted, plain = _with_pixel_refiner(tmp_path, 1.0)
    assert fitted.model.pixel_refiner is not None and plain.model.pixel_refiner is None
    e = np.array([[200.0, 150.0, 70.0, 50.0, 0.3], [420.0, 300.0, 65.0, 55.0, -0.8]])
    img = painted(e)
    img[..., 1] = np.maximum(img[..., 1], 80)  # a greenish backdrop
    for scale, moved in ((0.4, True), (1.0, False)):
        a = fitted.predict([img], scale=scale)[0]
        b = plain.predict([img], scale=scale)[0]
        assert np.allclose(a["scores"], b["scores"]) and np.allclose(a["visible_boxes"], b["visible_boxes"])
        if not len(b["ellipses"]):
            continue
        ratio = a["ellipses"][:, 2:4] / b["ellipses"][:, 2:4]
        assert np.allclose(ratio, np.exp(0.1) if moved else 1.0, rtol=1e-4)
        assert np.allclose(a["ellipses"][:, :2], b["ellipses"][:, :2], atol=1e-3)


def test_fit_script_adds_the_head_and_keeps_the_rest(tmp_path):
    ann = write_tiny_coco(tmp_path / "set", 4, seed=5)
    out = tmp_path / "fitted.safetensors"
    src = _without_pixel_refiner(tmp_path)
    cmd = [sys.executable, str(ROOT / "scripts" / "fit_pixel_refiner.py"), "--weights", str(src), "--train-set",
           str(ann), "--val-set", str(ann), "--out", str(out), "--epochs", "1", "--batch-size", "8",
           "--cache-dir", str(tmp_path / "cache")]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert "all scales:" in r.stdout and "box IoU" in r.stdout
    before, after = load_weights(src), load_weights(out)
    assert after.config == replace(before.config, pixel_refiner_head=True)
    assert after.metadata["note"] == "kept" and after.metadata["pixel_refiner_fit"]["samples"][0] > 0
    assert all(k.startswith("pixel_refiner.") for k in set(after.state_dict) - set(before.state_dict))
    assert all(torch.equal(before.state_dict[k], after.state_dict[k]) for k in before.state_dict)
    assert list((tmp_path / "cache").glob("pixref_*.npz"))
    bad = subprocess.run(cmd[:-2] + ["--set-weights", "1,2"], capture_output=True, text=True, cwd=ROOT)
    assert bad.returncode == 2 and "--set-weights" in bad.stderr


def test_the_collection_cache_is_keyed_by_the_detector_not_by_its_pixel_refiner(tmp_path):
    sys.path.insert(0, str(ROOT / "scripts"))
    import fit_pixel_refiner as fit

    src = _without_pixel_refiner(tmp_path)
    plain = load_weights(src)
    with_head = load_weights(SHIPPED)
    assert with_head.config.pixel_refiner_head and not plain.config.pixel_refiner_head
    assert fit.detector_fingerprint(plain) == fit.detector_fingerprint(with_head)
    changed = dict(plain.state_dict)
    k = "roi_heads.ellipse_head.cls_score.weight"
    changed[k] = changed[k] + 1
    assert fit.detector_fingerprint(replace(plain, state_dict=changed)) != fit.detector_fingerprint(plain)
    other_config = replace(plain.config, fruit_px=plain.config.fruit_px + 8)
    assert fit.detector_fingerprint(replace(plain, config=other_config)) != fit.detector_fingerprint(plain)


def test_a_training_set_can_be_enlarged_and_its_gt_follows(tmp_path):
    sys.path.insert(0, str(ROOT / "scripts"))
    import fit_pixel_refiner as fit

    from detector.augment import resize_affine, transform_known_ellipses
    from detector.dataset import read_ellipse_coco

    assert fit.parse_set("a/b.json") == ("a/b.json", 1.0) and fit.parse_set("a/b.json@2.5") == ("a/b.json", 2.5)
    try:
        fit.parse_set("a/b.json@0.5")
        raise AssertionError("a shrinking factor must be refused")
    except fit.InputError as exc:
        assert "[1, 8]" in str(exc)
    ann = write_tiny_coco(tmp_path / "set", 1, seed=5)
    rec = read_ellipse_coco(ann)[0]
    big = fit.load_image(rec.path, 2.0)
    assert big.shape[:2] == (2 * rec.height, 2 * rec.width)
    e = transform_known_ellipses(rec.ellipses, resize_affine(rec.width, rec.height, big.shape[1], big.shape[0]))
    assert np.allclose(e[:, :2], (rec.ellipses[:, :2] + 0.5) * 2 - 0.5)
    assert np.allclose(e[:, 2:4], 2 * rec.ellipses[:, 2:4])
