"""Camera-level appearance jitter: seeded, same size and type, and it really changes the image."""
from __future__ import annotations

import numpy as np

from detector.photometric import PhotometricParams, jitter_appearance


def _image() -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)


def test_jitter_is_a_pure_function_of_the_seed():
    img = _image()
    a = jitter_appearance(img, np.random.default_rng(5))
    b = jitter_appearance(img, np.random.default_rng(5))
    c = jitter_appearance(img, np.random.default_rng(6))
    assert a.shape == img.shape and a.dtype == np.uint8
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert np.array_equal(img, _image())  # the input is not modified


def test_each_effect_changes_the_image_and_none_is_identity():
    img = _image()
    none = PhotometricParams(white_balance_sigma=0.0, exposure=(1.0, 1.0), gamma=(1.0, 1.0), contrast=(1.0, 1.0),
                             saturation=(1.0, 1.0), hue_shift=0.0, blur_prob=0.0, motion_blur_prob=0.0,
                             noise_prob=0.0, jpeg_prob=0.0)
    assert np.abs(jitter_appearance(img, np.random.default_rng(1), none).astype(int) - img).max() <= 1
    from dataclasses import replace
    for change in (dict(exposure=(1.4, 1.4)), dict(blur_prob=1.0), dict(noise_prob=1.0, noise_sigma=(0.05, 0.05)),
                   dict(jpeg_prob=1.0, jpeg_quality=(30, 30)), dict(saturation=(0.3, 0.3))):
        out = jitter_appearance(img, np.random.default_rng(1), replace(none, **change))
        assert np.abs(out.astype(int) - img).mean() > 2, change
