"""Horizontal-flip test-time augmentation: the mirror mapping, the fusion of the two passes, and
``predict(..., flip=True)`` end to end (it must commute with mirroring the input)."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from detector.config import ModelConfig
from detector.flip_tta import UNPAIRED_SCORE, fuse_flip_pair, mirror_detections
from detector.inference import EllipseDetector
from quadric_slam.ellipse import abs_angle_difference, ellipse_from_center_and_shape, ellipse_shape_matrix
from tests.detector.test_native_scale import BlobDetector, blob_detector, disc_image


def dets(ellipses, scores, sigmas=True) -> dict:
    e = np.asarray(ellipses, float).reshape(-1, 5)
    boxes = np.stack([e[:, 0] - e[:, 2], e[:, 1] - e[:, 2], e[:, 0] + e[:, 2], e[:, 1] + e[:, 2]], axis=1)
    return {"ellipses": e, "scores": np.asarray(scores, float), "visible_boxes": boxes,
            "sigmas": np.full((len(e), 5), 0.5) if sigmas else None}


ellipse = st.tuples(st.floats(0, 300), st.floats(0, 200), st.floats(8, 40), st.floats(0.3, 1.0),
                    st.floats(-1.5, 1.5)).map(lambda t: [t[0], t[1], t[2], t[2] * t[3], t[4]])


@settings(max_examples=40, deadline=None)
@given(st.lists(ellipse, min_size=1, max_size=6), st.integers(64, 400))
def test_mirroring_twice_is_the_identity_and_mirrors_the_angle(es, width):
    d = dets(es, np.linspace(0.9, 0.2, len(es)))
    m = mirror_detections(d, width)
    e, em = d["ellipses"], m["ellipses"]
    assert np.allclose(em[:, 0], width - 1 - e[:, 0]) and np.allclose(em[:, 1], e[:, 1])
    assert np.allclose(em[:, 2:4], e[:, 2:4], rtol=1e-6)
    elongated = e[:, 2] > e[:, 3] * 1.01
    assert np.allclose(abs_angle_difference(em[elongated, 4], -e[elongated, 4]), 0, atol=1e-6)
    assert np.allclose(m["visible_boxes"][:, [0, 2]], width - 1 - d["visible_boxes"][:, [2, 0]])
    back = mirror_detections(m, width)
    assert np.allclose(back["ellipses"][:, :4], e[:, :4], rtol=1e-6)
    assert np.allclose(back["visible_boxes"], d["visible_boxes"])


def test_the_shape_matrix_round_trip():
    e = np.array([[10.0, 20.0, 12.0, 5.0, 0.7], [0.0, 0.0, 3.0, 3.0, 0.0]])
    back = ellipse_from_center_and_shape(e[:, :2], ellipse_shape_matrix(e))
    assert np.allclose(back[0], e[0]) and np.allclose(back[1, :4], e[1, :4])


def test_a_pair_fuses_to_the_mean_and_a_lone_detection_keeps_half_its_score():
    # one object seen by both passes at +-0.2 rad around 0.1, one seen by the first pass only
    d = dets([[50, 50, 20, 10, 0.3], [200, 80, 15, 15, 0.0]], [0.9, 0.8])
    m = dets([[52, 50, 20, 10, -0.1]], [0.7])
    f = fuse_flip_pair(d, m)
    assert len(f["scores"]) == 2
    assert f["scores"][0] == pytest.approx(0.8)  # the pair: mean score, highest first
    assert f["scores"][1] == pytest.approx(UNPAIRED_SCORE * 0.8)
    assert np.allclose(f["ellipses"][0, :2], [51, 50])
    assert f["ellipses"][0, 4] == pytest.approx(0.1, abs=1e-3)  # the mean of 0.3 and -0.1
    assert f["ellipses"][0, 2] > f["ellipses"][0, 3]
    assert np.allclose(f["ellipses"][1], [200, 80, 15, 15, 0.0])
    assert f["sigmas"].shape == (2, 5)


def test_angles_either_side_of_vertical_average_to_vertical():
    # +80 deg and -80 deg are 20 deg apart across the vertical: the fusion gives 90 deg, not 0
    d = dets([[50, 50, 20, 8, np.deg2rad(80)]], [0.9])
    m = dets([[50, 50, 20, 8, np.deg2rad(-80)]], [0.9])
    f = fuse_flip_pair(d, m)
    assert abs_angle_difference(f["ellipses"][0, 4], np.pi / 2) < 1e-6


def test_fusing_a_set_with_itself_changes_nothing_and_empty_sets_work():
    d = dets([[50, 50, 20, 10, 0.3], [120, 60, 12, 9, -1.0]], [0.9, 0.6])
    f = fuse_flip_pair(d, d)
    assert np.allclose(f["ellipses"], d["ellipses"]) and np.allclose(f["scores"], d["scores"])
    empty = dets(np.zeros((0, 5)), np.zeros(0))
    g = fuse_flip_pair(d, empty)
    assert np.allclose(g["scores"], UNPAIRED_SCORE * d["scores"])
    assert len(fuse_flip_pair(empty, empty)["scores"]) == 0
    assert fuse_flip_pair(d, dets(np.zeros((0, 5)), np.zeros(0), sigmas=False))["sigmas"] is None


def test_predict_with_flip_commutes_with_mirroring_the_image():
    det = blob_detector(tile=640, overlap=160)
    # asymmetric discs, one cut by the image's right edge
    img = disc_image(300, 200, [(60, 70, 16), (180, 120, 20), (292, 40, 14)])
    a = det.predict([img], scale=1.0, flip=True)[0]
    b = det.predict([np.ascontiguousarray(img[:, ::-1])], scale=1.0, flip=True)[0]
    assert len(a["scores"]) == len(b["scores"]) == 3
    bm = mirror_detections(b, 300)
    ka, kb = np.lexsort(a["ellipses"][:, :2].T), np.lexsort(bm["ellipses"][:, :2].T)
    assert np.allclose(a["ellipses"][ka, :4], bm["ellipses"][kb, :4], atol=1e-3)
    assert np.allclose(a["scores"], 0.9)  # every disc found by both passes
    plain = det.predict([img], scale=1.0)[0]
    kp = np.lexsort(plain["ellipses"][:, :2].T)
    assert np.allclose(a["ellipses"][ka, :2], plain["ellipses"][kp, :2], atol=0.6)
    assert a["scale"] == 1.0


def test_flip_on_a_fixed_size_model_maps_back_to_the_input_pixels():
    det = EllipseDetector(BlobDetector(), ModelConfig(image_size=128), torch.device("cpu"))
    img = disc_image(256, 192, [(60, 70, 16), (180, 120, 20)])
    plain = det.predict([img])[0]
    both = det.predict([img], flip=True)[0]
    assert len(both["scores"]) == 2 and np.allclose(both["scores"], 0.9)
    kp, kb = np.lexsort(plain["ellipses"][:, :2].T), np.lexsort(both["ellipses"][:, :2].T)
    assert np.allclose(both["ellipses"][kb, :2], plain["ellipses"][kp, :2], atol=1.0)
    assert np.allclose(both["ellipses"][kb, :2], [[60, 70], [180, 120]], atol=1.5)
