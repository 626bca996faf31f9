"""Native-scale detection: tiling and merging, the automatic scale choice, and the mixed training
crops with their loss masks (circles without an angle, box-only objects without an ellipse)."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch
from torch import nn

from detector.augment import Sample
from detector.config import ModelConfig
from detector.dataset import EllipseDetectionDataset, ImageRecord
from detector.inference import EllipseDetector
from detector.losses import ellipse_regression_loss, laplace_nll_loss
from detector.mixed_data import CropParams, MixedCropDataset, make_mixed_target, object_diameters
from detector.model import build_model
from detector.scale_choice import Probe, choose_working_scale, probe_scales
from detector.tiling import cut_by_inner_edge, merge_detections, tile_grid


# ----------------------------------------------------------------------------- a detector of bright blobs


class BlobDetector(nn.Module):
    """Stands in for a trained model: every bright connected blob of a crop is one detection, its
    ellipse from the blob's second moments, its visible box from its pixels (crop pixels)."""

    def forward(self, images):
        out = []
        for img in images:
            grey = (img.mean(dim=0).numpy() > 0.5).astype(np.uint8)
            n, labels = cv2.connectedComponents(grey)
            ells, boxes = [], []
            for k in range(1, n):
                v, u = np.nonzero(labels == k)
                if len(u) < 5:
                    continue
                c = np.array([u.mean(), v.mean()])
                cov = np.cov(np.stack([u, v]))
                w, vec = np.linalg.eigh(cov)
                a, b = 2 * np.sqrt(w[1]), 2 * np.sqrt(w[0])
                ells.append([c[0], c[1], a, b, math.atan2(vec[1, 1], vec[0, 1])])
                boxes.append([u.min() - 0.5, v.min() - 0.5, u.max() + 0.5, v.max() + 0.5])
            m = len(ells)
            out.append({"ellipses": torch.tensor(ells, dtype=torch.float32).reshape(m, 5),
                        "boxes": torch.tensor(boxes, dtype=torch.float32).reshape(m, 4),
                        "scores": torch.full((m,), 0.9), "labels": torch.ones(m, dtype=torch.int64)})
        return out


def blob_detector(tile: int, overlap: int, fruit_px: float = 32.0) -> EllipseDetector:
    cfg = ModelConfig(image_size=0, tile_size=tile, tile_overlap=overlap, fruit_px=fruit_px)
    return EllipseDetector(BlobDetector(), cfg, torch.device("cpu"))


def disc_image(w: int, h: int, discs: list[tuple[float, float, float]]) -> np.ndarray:
    img = np.zeros((h, w, 3), np.uint8)
    for cx, cy, r in discs:
        cv2.circle(img, (int(round(cx)), int(round(cy))), int(round(r)), (255, 255, 255), -1)
    return img


# ----------------------------------------------------------------------------- tiling


def test_tile_grid_covers_the_image_with_the_overlap():
    tiles = tile_grid(1000, 700, 400, 100)
    cover = np.zeros((700, 1000), bool)
    for x0, y0, x1, y1 in tiles:
        assert x1 - x0 <= 400 and y1 - y0 <= 400
        cover[y0:y1, x0:x1] = True
    assert cover.all()
    xs = sorted({t[0] for t in tiles})
    assert all(b - a <= 300 for a, b in zip(xs, xs[1:]))  # neighbours overlap by >= 100 px
    assert tile_grid(128, 96, 400, 100) == [(0, 0, 128, 96)]


def test_cut_flags_only_inner_edges():
    tile = (0, 0, 400, 400)  # at the image's top-left corner: only the right and bottom edges are inner
    boxes = np.array([[-0.5, 10, 30, 40], [380, 10, 399.5, 40], [100, 100, 150, 150]])
    assert cut_by_inner_edge(boxes, tile, 1000, 1000).tolist() == [False, True, False]
    assert cut_by_inner_edge(boxes, tile, 400, 400).tolist() == [False, False, False]


def test_fruit_cut_by_a_tile_border_becomes_one_detection():
    # a disc across the border between the first two tile columns (tiles start at 0 and 156)
    img = disc_image(600, 300, [(250.0, 150.0, 30.0), (60.0, 60.0, 20.0)])
    det = blob_detector(tile=256, overlap=100)
    out = det.predict([img], scale=1.0)[0]
    assert len(out["scores"]) == 2
    big = out["ellipses"][np.argmax(out["ellipses"][:, 2])]
    assert abs(big[0] - 250) < 1.0 and abs(big[1] - 150) < 1.0 and abs(big[2] - 30) < 1.5


def test_merge_prefers_the_uncut_detection_and_keeps_a_lone_cut_one():
    whole = {"ellipses": np.array([[100.0, 50, 20, 20, 0]]), "scores": np.array([0.6]),
             "visible_boxes": np.array([[80.0, 30, 120, 70]]), "sigmas": None}
    part = {"ellipses": np.array([[102.0, 50, 18, 18, 0], [400.0, 50, 20, 20, 0]]), "scores": np.array([0.9, 0.8]),
            "visible_boxes": np.array([[90.0, 30, 120, 70], [380.0, 30, 420, 70]]), "sigmas": None}
    out = merge_detections([whole, part], [np.array([False]), np.array([True, True])])
    assert len(out["scores"]) == 2
    assert np.allclose(out["ellipses"][:, 0], [400.0, 100.0])  # highest score first; the uncut one won at x=100


def test_tiles_and_whole_image_agree():
    rng = np.random.default_rng(3)
    discs: list[tuple[float, float, float]] = []
    while len(discs) < 25:  # separate discs, so every blob is one object
        d = (rng.uniform(30, 870), rng.uniform(30, 570), rng.uniform(10, 25))
        if all(math.hypot(d[0] - e[0], d[1] - e[1]) > d[2] + e[2] + 4 for e in discs):
            discs.append(d)
    img = disc_image(900, 600, discs)
    whole = blob_detector(tile=1024, overlap=100).predict([img], scale=1.0)[0]
    tiled = blob_detector(tile=256, overlap=96).predict([img], scale=1.0)[0]
    assert len(whole["scores"]) == len(tiled["scores"])
    a = whole["ellipses"][np.lexsort(whole["ellipses"][:, :2].T)]
    b = tiled["ellipses"][np.lexsort(tiled["ellipses"][:, :2].T)]
    assert np.allclose(a[:, :4], b[:, :4], atol=1e-3)  # discs: theta is arbitrary


def test_the_merge_uses_the_ellipses_bounding_boxes():
    from quadric_slam.ellipse import ellipse_bbox

    b = ellipse_bbox(np.array([[0.0, 0.0, 2.0, 1.0, np.pi / 2]]))
    assert np.allclose(b, [[-1, -2, 1, 2]])


# ----------------------------------------------------------------------------- scale choice


def test_probe_ladder_and_choice():
    assert probe_scales(128, 128) == [1.0]
    assert probe_scales(4000, 3000)[:3] == [1.0, 1 / 3, 1 / 9]
    # fruit 300 px across at native: the 1/9 probe sees them at 33 px and wins
    probes = [Probe(1.0, False, np.array([40.0, 30.0]), np.array([0.55, 0.3])),
              Probe(1 / 3, False, np.array([300.0, 310.0, 290.0]), np.array([0.9, 0.8, 0.9])),
              Probe(1 / 9, True, np.array([300.0, 305.0, 295.0, 290.0]), np.array([0.9, 0.9, 0.9, 0.95]))]
    scale, reuse = choose_working_scale(probes, 32.0)
    assert reuse is probes[2] and scale == pytest.approx(1 / 9)
    # nothing confident: native scale, reusing the native probe when it covered the image
    none = [Probe(1.0, True, np.array([30.0]), np.array([0.2]))]
    assert choose_working_scale(none, 32.0) == (1.0, none[0])
    # a clear size far from any probe: a new scale, no reuse
    scale, reuse = choose_working_scale([Probe(1.0, True, np.array([60.0] * 5), np.full(5, 0.9))], 32.0)
    assert reuse is None and scale == pytest.approx(32 / 60)


def test_automatic_scale_finds_the_disc_size():
    # discs 64 px across: the native probe sees them, the working scale brings them to fruit_px
    img = disc_image(400, 300, [(100, 100, 32), (250, 150, 32), (330, 240, 32)])
    out = blob_detector(tile=512, overlap=128, fruit_px=32.0).predict([img])[0]
    assert out["scale"] == pytest.approx(0.5, rel=0.05)
    assert len(out["scores"]) == 3
    assert np.allclose(np.sort(out["ellipses"][:, 2]), 32.0, atol=1.5)  # mapped back to input pixels
    fixed = blob_detector(tile=512, overlap=128, fruit_px=32.0).predict([img], fruit_px=64.0)[0]
    assert fixed["scale"] == pytest.approx(0.5)


def test_the_final_pass_does_not_run_a_probes_tiles_again(monkeypatch):
    # a 1500 x 1000 image of 40 px discs: 6 tiles at scale 1, the native probe runs 4 of them, the
    # working scale snaps to 1, and the final pass runs only the other 2 -- with the same detections
    # as a fixed-scale pass over all 6
    rng = np.random.default_rng(3)
    discs = [(float(x), float(y), 20.0) for x, y in zip(rng.uniform(40, 1460, 30), rng.uniform(40, 960, 30))]
    img = disc_image(1500, 1000, discs)
    det = blob_detector(tile=640, overlap=160, fruit_px=32.0)
    shapes = []
    run = EllipseDetector._run_jobs

    def spy(self, jobs, batch_size):
        shapes.append(len(jobs))
        return run(self, jobs, batch_size)

    monkeypatch.setattr(EllipseDetector, "_run_jobs", spy)
    auto = det.predict([img])[0]
    assert auto["scale"] == 1.0
    n_tiles = len(det._tile_jobs(img, 1.0)[0])
    native_probe, final = shapes[0], shapes[-1]
    assert native_probe == 4 and final == n_tiles - 4
    shapes.clear()
    fixed = det.predict([img], scale=1.0)[0]
    assert shapes == [n_tiles]
    order_a, order_f = np.lexsort(auto["ellipses"][:, :2].T), np.lexsort(fixed["ellipses"][:, :2].T)
    np.testing.assert_allclose(auto["ellipses"][order_a], fixed["ellipses"][order_f], atol=1e-4)


def test_target_fruit_px_sets_the_working_size_but_not_the_vote_band():
    # discs 100 px across; trained on 32 px objects, calibrated to see them at 48 px
    img = disc_image(500, 400, [(120, 120, 50), (300, 200, 50), (380, 320, 50)])
    det = blob_detector(tile=640, overlap=128, fruit_px=32.0)
    det.config.target_fruit_px = 48.0
    assert det.target_fruit_px == 48.0
    out = det.predict([img])[0]
    assert out["scale"] == pytest.approx(0.48, rel=0.05)
    assert len(out["scores"]) == 3 and np.allclose(out["ellipses"][:, 2], 50.0, atol=2.0)
    # --fruit-px: the given diameter is brought to the target
    assert det.predict([img], fruit_px=96.0)[0]["scale"] == pytest.approx(0.5)
    # the choice itself: the median vote goes to the target; votes are still judged against fruit_px
    probe = Probe(1 / 3, True, np.array([100.0, 96.0, 104.0]), np.full(3, 0.9))
    assert choose_working_scale([probe], 32.0, 48.0)[0] == pytest.approx(0.48)
    assert choose_working_scale([probe], 32.0)[0] == pytest.approx(1 / 3)  # snaps to the probe
    too_big = Probe(1.0, True, np.array([100.0]), np.array([0.9]))  # 100 px at the probe: outside 2 x 32
    assert too_big.support(32.0) == 0.0



def test_smaller_probes_run_only_when_the_native_probe_is_not_the_answer(monkeypatch):
    calls = []
    run = EllipseDetector._run_probes

    def spy(self, images, jobs, *args):
        calls.append([s for _, s in jobs])
        return run(self, images, jobs, *args)

    monkeypatch.setattr(EllipseDetector, "_run_probes", spy)
    det = blob_detector(tile=512, overlap=128, fruit_px=32.0)
    # discs 34 px across: the native probe covers the image and is the answer; no 1/3 probe
    small = det.predict([disc_image(400, 300, [(100, 100, 17), (250, 150, 17), (330, 240, 17)])])[0]
    assert small["scale"] == 1.0 and len(small["scores"]) == 3
    assert [c for c in calls if c] == [[1.0]]
    # discs 120 px across: the native probe sees them too large, so the 1/3 probe runs and wins
    calls.clear()
    big = det.predict([disc_image(400, 300, [(100, 100, 60), (280, 180, 60)])])[0]
    assert [c for c in calls if c] == [[1.0], [pytest.approx(1 / 3)]]
    assert big["scale"] == pytest.approx(1 / 3, rel=0.25) and len(big["scores"]) == 2


# ----------------------------------------------------------------------------- loss masks


def test_term_mask_removes_exactly_the_masked_terms():
    pred = torch.randn(4, 6, requires_grad=True)
    target = torch.randn(4, 6)
    mask = torch.ones(4, 6, dtype=torch.bool)
    mask[1, -1] = False
    full = ellipse_regression_loss(pred, target, 8, term_mask=mask)
    changed = target.clone()
    changed[1, -1] += 0.3  # the masked term's target does not matter
    assert torch.allclose(full, ellipse_regression_loss(pred, changed, 8, term_mask=mask))
    full.backward()
    assert pred.grad[1, -1] == 0 and pred.grad[1, 0] != 0
    scales = torch.rand(4, 6) + 0.1
    nll = laplace_nll_loss(pred - target, scales, 8, mask)
    assert torch.allclose(nll, laplace_nll_loss(pred - changed, scales, 8, mask))


def _losses(targets, seed=0):
    torch.manual_seed(0)
    model = build_model(ModelConfig(image_size=0, rpn_pre_nms_top_n_train=100, rpn_post_nms_top_n_train=50)).train()
    img = torch.rand(3, 96, 96, generator=torch.Generator().manual_seed(1))
    torch.manual_seed(seed)
    return model([img], targets)


def _target(theta: float, **flags):
    t = {"boxes": torch.tensor([[20.0, 20.0, 60.0, 60.0]]), "labels": torch.ones(1, dtype=torch.int64),
         "ellipses": torch.tensor([[40.0, 40.0, 20.0, 20.0, theta]])}
    t.update({k: torch.tensor([v]) for k, v in flags.items()})
    return [t]


def test_circle_angle_is_masked_and_box_only_trains_no_ellipse():
    a = _losses(_target(0.0, angle_known=False))
    b = _losses(_target(1.2, angle_known=False))
    assert torch.allclose(a["loss_ellipse"], b["loss_ellipse"]) and a["loss_ellipse"] > 0
    c = _losses(_target(0.0, angle_known=True))
    d = _losses(_target(1.2, angle_known=True))
    assert not torch.allclose(c["loss_ellipse"], d["loss_ellipse"])  # the switch is not ignored
    box_only = _losses(_target(float("nan"), ellipse_known=False, angle_known=False))
    for key in ("loss_ellipse", "loss_occlusion", "loss_sigma"):
        assert box_only[key] == 0 and torch.isfinite(box_only[key])
    assert box_only["loss_classifier"] > 0 and box_only["loss_box_reg"] >= 0


# ----------------------------------------------------------------------------- mixed crops


def _set(tmp_path, name, w, h, boxes, ellipses, masks=False):
    img = np.full((h, w, 3), 90, np.uint8)
    path = tmp_path / f"{name}.png"
    cv2.imwrite(str(path), img)
    rec = ImageRecord(1, path.name, path, w, h, np.asarray(boxes, float), np.asarray(ellipses, float),
                      np.full(len(boxes), np.nan), [], [])
    return EllipseDetectionDataset(tmp_path / "none.json", 0, None, 0, True, records=[rec])


def test_mixed_crops_scale_flags_and_quarter_turns(tmp_path):
    circles = _set(tmp_path, "c", 300, 200, [[80, 80, 120, 120], [150, 60, 190, 100]],
                   [[100, 100, 20, 20, 0], [170, 80, 20, 20, 0]])
    pears = _set(tmp_path, "p", 640, 640, [[100, 100, 180, 160], [300, 300, 380, 390]],
                 np.full((2, 5), np.nan))
    params = CropParams(crop_size=128, fruit_px=32.0, scale_jitter=(1.0, 1.0), photometric=None)
    ds = MixedCropDataset([circles, pears], [1, 1], params, seed=0, samples_per_epoch=40)
    assert ds.base_scales[0] == pytest.approx(32 / 40)
    for i in range(40):
        img, t = ds.sample(i, epoch=i % 3)
        assert max(img.shape[1:]) <= 128
        k, _ = ds.locate(i, i % 3)
        if len(t["boxes"]) == 0:
            continue
        if k == 0:  # circles: ellipse known, no angle, 40 px -> 32 px
            assert t["ellipse_known"].all() and not t["angle_known"].any()
            assert torch.allclose(t["ellipses"][:, 2], torch.tensor(16.0), atol=1e-3)
        else:  # box-only: no ellipse; quarter turns keep the boxes exact
            assert not t["ellipse_known"].any()
            s = ds.base_scales[1]
            sides = torch.stack([t["boxes"][:, 2] - t["boxes"][:, 0], t["boxes"][:, 3] - t["boxes"][:, 1]], 1)
            # an arbitrary rotation would inflate the boxes beyond their longest side (90 px)
            assert float((sides / s).max()) <= 91.0  # 1 px: the scaled image size is rounded


def test_unknown_ellipse_placeholder_is_finite():
    s = Sample(np.zeros((10, 10, 3), np.uint8), np.array([[1.0, 2, 5, 8]]), np.full((1, 5), np.nan))
    t = make_mixed_target(s)
    assert torch.isfinite(t["ellipses"]).all() and not t["ellipse_known"][0]
    assert object_diameters(np.array([[0, 0, 4, 9]]), np.full((1, 5), np.nan))[0] == pytest.approx(6.0)


def test_a_12_megapixel_photo_with_big_fruit():
    # 4000 x 3000 with fruit 300 px across: the 1/9 probe sees them at about 33 px and is reused
    centers = [(600 + 700 * i, 700 + 800 * j) for i in range(4) for j in range(3)]
    img = disc_image(4000, 3000, [(x, y, 150) for x, y in centers])
    out = blob_detector(tile=640, overlap=160).predict([img])[0]
    assert out["scale"] == pytest.approx(1 / 9)
    assert len(out["scores"]) == len(centers)
    got = out["ellipses"][np.lexsort(np.round(out["ellipses"][:, :2] / 50).T)]
    want = np.array(sorted(centers, key=lambda c: (c[1], c[0])), float)
    assert np.abs(got[:, :2] - want).max() < 3.0 and np.abs(got[:, 2] - 150).max() < 6.0


def test_a_small_first_image_does_not_spoil_later_ones():
    # torchvision's MultiScaleRoIAlign guesses the strides from its first batch and keeps them;
    # a small padded image used to make that guess wrong for every later image
    torch.manual_seed(0)
    cfg = ModelConfig(image_size=0, score_thresh=0.0)
    model = build_model(cfg).eval()
    big = torch.rand(3, 202, 308, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        fresh = model([big])[0]["scores"]
        model([torch.rand(3, 67, 103)])
        again = model([big])[0]["scores"]
        model2 = build_model(cfg).eval()
        model2.load_state_dict(model.state_dict())
        model2([torch.rand(3, 67, 103)])  # a new model whose first image is small
        after_small = model2([big])[0]["scores"]
    assert torch.equal(fresh, again) and torch.equal(fresh, after_small)


def test_export_from_a_training_checkpoint(tmp_path):
    from detector.train import save_checkpoint
    from detector.weights_io import export_weights, load_weights

    cfg = ModelConfig(image_size=0)
    model = build_model(cfg)
    from detector.config import TrainConfig
    tc = TrainConfig(model=cfg)
    save_checkpoint(tmp_path / "checkpoint.pt", iteration=7, total_iters=10, train_config=tc.to_dict(),
                    model=model.state_dict())
    w, _ = export_weights(tmp_path / "checkpoint.pt", tmp_path / "w.safetensors", fp16=True)
    loaded = load_weights(w)
    assert loaded.config.image_size == 0 and loaded.metadata["iterations"] == 7
    k = "backbone.body.conv1.weight"
    assert loaded.state_dict[k].dtype.is_floating_point
    assert np.allclose(loaded.state_dict[k].float().numpy(), model.state_dict()[k].half().float().numpy())


def test_score_logit_shift_moves_scores_but_not_their_order():
    import dataclasses

    torch.manual_seed(0)
    cfg = ModelConfig(image_size=0, score_thresh=0.0)
    model = build_model(cfg).eval()
    shifted = build_model(dataclasses.replace(cfg, score_logit_shift=1.0)).eval()
    shifted.load_state_dict(model.state_dict())
    img = torch.rand(3, 96, 128, generator=torch.Generator().manual_seed(4))
    with torch.no_grad():
        a, b = model([img])[0], shifted([img])[0]
    assert torch.allclose(a["boxes"], b["boxes"]) and len(a["scores"]) > 3
    expect = torch.sigmoid(torch.logit(a["scores"].double()) - 1.0).float()
    assert torch.allclose(b["scores"], expect, atol=1e-5)
