"""Augmentation keeps the ellipse exact: image and annotation go through the same affine map."""
from __future__ import annotations

import cv2
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from pycocotools import mask as mask_utils

from detector.augment import (
    AugmentParams,
    Sample,
    apply_affine,
    augment_sample,
    boxes_from_masks,
    compose_affine,
    hflip_affine,
    invert_affine,
    random_affine,
    resize_affine,
    rotation_affine,
    shift_affine,
    transform_box_corners,
    transform_ellipses,
)
from quadric_slam.ellipse import ellipse_to_conic, fit_ellipse_to_points, sample_ellipse_points
from quadric_slam.iou import mask_iou, rasterize_ellipse

W = H = 128


def _render(ellipse, w=W, h=H, ss=8) -> np.ndarray:
    """Anti-aliased white ellipse on black: the implicit-equation rasteriser on an ss x finer grid, area-averaged."""
    fine = transform_ellipses(np.asarray(ellipse, float)[None], resize_affine(w, h, w * ss, h * ss))[0]
    big = rasterize_ellipse(fine, w * ss, h * ss).astype(np.float32)
    small = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA)
    return np.repeat((small * 255 + 0.5).astype(np.uint8)[..., None], 3, axis=2)


def _fit_contour(mask: np.ndarray) -> np.ndarray:
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    pts = max(contours, key=len).reshape(-1, 2).astype(float)
    return fit_ellipse_to_points(pts)


ellipses = st.tuples(st.floats(44, 84), st.floats(44, 84), st.floats(12, 26), st.floats(8, 22),
                     st.floats(-1.5, 1.5)).map(np.array)


@settings(max_examples=25, deadline=None)
@given(e=ellipses, seed=st.integers(0, 10_000))
def test_random_augmentation_keeps_the_ellipse_exact(e, seed):
    """Render, augment image + annotation, compare the warped image's mask with the transformed ellipse."""
    img = _render(e)
    mask = rasterize_ellipse(e, W, H)
    sample = Sample(img, boxes_from_masks(mask[None]), e[None], mask[None])
    params = AugmentParams(flip_prob=0.5, rotation_prob=1.0, max_rotation_deg=180, max_shift_frac=0.08,
                           min_visible_fraction=0.0, min_visible_pixels=1)
    out, a = augment_sample(sample, np.random.default_rng(seed), W, params)
    assert len(out.ellipses) == 1
    warped = out.image[..., 0] > 127
    expected = rasterize_ellipse(out.ellipses[0], W, H)
    assert mask_iou(warped, expected) > 0.97
    fitted = _fit_contour(warped)
    assert np.hypot(*(fitted[:2] - out.ellipses[0, :2])) < 0.5
    # the box recomputed from the warped visible mask is the box of the transformed ellipse's pixels
    assert np.abs(out.boxes[0] - boxes_from_masks(expected[None])[0]).max() <= 1.0


def test_boundary_points_map_onto_the_transformed_ellipse():
    e = np.array([[60.0, 50.0, 20.0, 9.0, 0.4], [30.0, 90.0, 12.0, 11.0, -1.2]])
    a = compose_affine(resize_affine(128, 96, 200, 150), hflip_affine(200), rotation_affine(0.9, 200, 150),
                       shift_affine(3.5, -7.25))
    out = transform_ellipses(e, a)
    pts = sample_ellipse_points(e, 50) @ a[:, :2].T + a[:, 2]
    conics = ellipse_to_conic(out)
    hom = np.concatenate([pts, np.ones(pts.shape[:-1] + (1,))], axis=-1)
    vals = np.einsum("nki,nij,nkj->nk", hom, conics, hom)
    assert np.abs(vals).max() < 1e-9
    back = transform_ellipses(out, invert_affine(a))
    np.testing.assert_allclose(back, e, atol=1e-9)


def test_flip_twice_and_box_corners_are_exact():
    f = hflip_affine(128)
    np.testing.assert_allclose(compose_affine(f, f), np.eye(3)[:2], atol=1e-12)
    boxes = np.array([[10.0, 20.0, 30.0, 50.0]])
    np.testing.assert_allclose(transform_box_corners(boxes, f), [[97.0, 20.0, 117.0, 50.0]])
    # flipping the image moves pixel u to 127 - u exactly
    img = np.zeros((128, 128, 3), np.uint8)
    img[40, 10] = 255
    s = apply_affine(Sample(img, boxes, np.array([[20.0, 35.0, 10.0, 15.0, 0.0]])), f, 128, 128)
    assert s.image[40, 117, 0] == 255 and s.image[..., 0].sum() == 255
    np.testing.assert_allclose(s.ellipses[0, :2], [107.0, 35.0])


def test_objects_leaving_the_image_are_dropped():
    e = np.array([[10.0, 64.0, 8.0, 8.0, 0.0], [64.0, 64.0, 10.0, 8.0, 0.0]])
    masks = np.stack([rasterize_ellipse(x, W, H) for x in e])
    sample = Sample(_render(e[1]), boxes_from_masks(masks), e, masks)
    out = apply_affine(sample, shift_affine(-20.0, 0.0), W, H)
    assert len(out.ellipses) == 1
    np.testing.assert_allclose(out.ellipses[0, :2], [44.0, 64.0])
    # without masks the box of the corners is clipped and the same rule applies
    out2 = apply_affine(Sample(sample.image, sample.boxes, e), shift_affine(-20.0, 0.0), W, H)
    assert len(out2.ellipses) == 1


def test_rotation_box_from_mask_is_tighter_than_from_corners():
    e = np.array([64.0, 64.0, 30.0, 8.0, 0.0])
    mask = rasterize_ellipse(e, W, H)
    box = boxes_from_masks(mask[None])
    a = rotation_affine(np.pi / 4, W, H)
    with_mask = apply_affine(Sample(_render(e), box, e[None], mask[None]), a, W, H)
    without = apply_affine(Sample(_render(e), box, e[None]), a, W, H)
    w_mask = with_mask.boxes[0, 2] - with_mask.boxes[0, 0]
    w_corner = without.boxes[0, 2] - without.boxes[0, 0]
    # exact width of a 45-degree ellipse: 2 sqrt((a^2 + b^2) / 2) = 43.9 (+ pixel edges)
    assert abs(w_mask - 2 * np.sqrt((30**2 + 8**2) / 2)) < 2.0
    assert w_corner > w_mask + 10


def test_augmentation_is_a_function_of_the_seed():
    p = AugmentParams()
    a1 = random_affine(np.random.default_rng([0, 3, 7]), 128, 128, 128, 128, p)
    a2 = random_affine(np.random.default_rng([0, 3, 7]), 128, 128, 128, 128, p)
    a3 = random_affine(np.random.default_rng([0, 3, 8]), 128, 128, 128, 128, p)
    np.testing.assert_array_equal(a1, a2)
    assert not np.allclose(a1, a3)


def test_rle_masks_round_trip_through_pycocotools():
    e = np.array([64.0, 60.0, 20.0, 10.0, 0.3])
    m = rasterize_ellipse(e, W, H)
    rle = mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))
    np.testing.assert_array_equal(mask_utils.decode(rle).astype(bool), m)
    bx, by, bw, bh = mask_utils.toBbox(rle)
    # pycocotools' pixel-edge box is ours shifted by half a pixel
    np.testing.assert_allclose(boxes_from_masks(m[None])[0], [bx - 0.5, by - 0.5, bx + bw - 0.5, by + bh - 0.5])
