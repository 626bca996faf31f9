"""Procedural images: smooth noise, an orchard-like background, cluttered backgrounds.

All images are float32 RGB in [0, 1], shape ``(height, width, 3)``; every
function draws its randomness from the ``numpy.random.Generator`` it is given,
so one seed gives one image.
"""
from __future__ import annotations

import cv2
import numpy as np


def value_noise(rng: np.random.Generator, height: int, width: int, cells: int, channels: int = 1) -> np.ndarray:
    """Smooth noise in about [-1, 1]: a ``cells x cells`` grid of uniform values, bicubically upsampled.

    Returns ``(height, width)`` or ``(height, width, channels)`` float32.
    """
    cells = max(2, int(cells))
    grid = rng.uniform(-1.0, 1.0, (cells, cells, channels)).astype(np.float32)
    up = cv2.resize(grid, (width, height), interpolation=cv2.INTER_CUBIC)
    up = up.reshape(height, width, channels)
    return up[..., 0] if channels == 1 else up


def fractal_noise(rng: np.random.Generator, height: int, width: int, octaves: int = 4,
                  base_cells: int = 4) -> np.ndarray:
    """Sum of value-noise octaves (cells doubling, amplitude halving), normalised to about [-1, 1]."""
    out = np.zeros((height, width), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        out += amp * value_noise(rng, height, width, base_cells * 2**o)
        total += amp
        amp *= 0.5
    return out / total


def _hsv_to_rgb(h: float, s: float, v: float) -> np.ndarray:
    """One colour from HSV (all in [0, 1]) to RGB in [0, 1]."""
    hsv = np.array([[[h * 180.0, s * 255.0, v * 255.0]]], np.float32)
    return cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32) / 255.0


def hsv_color(h: float, s: float, v: float) -> np.ndarray:
    """RGB (3,) in [0, 1] of an HSV colour; hue wraps around."""
    return _hsv_to_rgb(float(h) % 1.0, float(np.clip(s, 0, 1)), float(np.clip(v, 0, 1)))


def orchard_background(rng: np.random.Generator, height: int, width: int, scale: float = 1.0) -> np.ndarray:
    """An out-of-focus orchard: sky gradient, foliage blobs with gaps, trunks, grass at the bottom.

    Positions and sizes defined in pixels (blob centres and axes, trunk positions,
    widths and lean, the defocus blur) are drawn at the base resolution
    ``(width / scale, height / scale)`` and multiplied by ``scale`` (the renderer
    passes ``size / 128``), so a larger render shows the same picture, sharper.
    """
    h, w = height, width
    bw, bh = (w, h) if scale == 1.0 else (max(1, round(w / scale)), max(1, round(h / scale)))  # draws at base scale

    def px(n) -> int:
        return int(n) if scale == 1.0 else int(round(int(n) * scale))

    yy = np.linspace(0.0, 1.0, h, dtype=np.float32)[:, None, None]
    sky_top = (np.array([0.45, 0.62, 0.88], np.float32) * rng.uniform(0.85, 1.1) if rng.random() < 0.7
               else np.full(3, rng.uniform(0.6, 0.85), np.float32))
    sky_low = np.clip(sky_top + rng.uniform(0.1, 0.3), 0, 1)
    img = sky_top * (1 - yy) + sky_low * yy
    img = np.broadcast_to(img, (h, w, 3)).copy()

    # foliage: a noise-thresholded canopy with holes to the sky
    canopy = fractal_noise(rng, h, w, octaves=4, base_cells=int(rng.integers(3, 6)))
    cover = rng.uniform(0.55, 0.9)
    threshold = np.quantile(canopy, 1.0 - cover)
    leaf_tone = fractal_noise(rng, h, w, octaves=3, base_cells=8)
    base_green = hsv_color(rng.uniform(0.22, 0.33), rng.uniform(0.45, 0.8), rng.uniform(0.25, 0.5))
    foliage = base_green[None, None, :] * (1.0 + 0.45 * leaf_tone[..., None])
    mask = (canopy > threshold).astype(np.float32)[..., None]
    img = img * (1 - mask) + foliage * mask

    # blobs of brighter / darker leaves
    for _ in range(int(rng.integers(25, 60))):
        color = hsv_color(rng.uniform(0.18, 0.36), rng.uniform(0.3, 0.85), rng.uniform(0.15, 0.7))
        center = (px(rng.integers(0, bw)), px(rng.integers(0, bh)))
        axes = (px(rng.integers(3, 14)), px(rng.integers(2, 9)))
        cv2.ellipse(img, center, axes, float(rng.uniform(0, 180)), 0, 360, color.tolist(), -1)

    # trunks and far branches
    for _ in range(int(rng.integers(0, 4))):
        color = hsv_color(rng.uniform(0.05, 0.1), rng.uniform(0.3, 0.6), rng.uniform(0.15, 0.4)).tolist()
        x = px(rng.integers(0, bw))
        x1 = x + px(rng.integers(-20, 20))
        cv2.line(img, (x, h), (x1, px(rng.integers(0, bh // 2))), color, max(1, px(rng.integers(2, 8))))

    # grass / ground at the bottom
    horizon = rng.uniform(0.65, 1.05)
    ground = hsv_color(rng.uniform(0.12, 0.28), rng.uniform(0.35, 0.7), rng.uniform(0.3, 0.6))
    g = np.clip((yy - horizon) * 8.0, 0, 1)
    img = img * (1 - g) + ground * (1 + 0.3 * value_noise(rng, h, w, 16)[..., None]) * g

    sigma = rng.uniform(1.5, 3.5) * scale  # out of focus
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), sigma)
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def clutter_background(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """Natural-looking clutter (stands in for the paper's Pascal images): gradients, noise, shapes, blur."""
    h, w = height, width
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    angle = rng.uniform(0, 2 * np.pi)
    ramp = (np.cos(angle) * xx + np.sin(angle) * yy) / max(h, w)
    c0 = hsv_color(rng.random(), rng.uniform(0.0, 0.5), rng.uniform(0.2, 0.9))
    c1 = hsv_color(rng.random(), rng.uniform(0.0, 0.5), rng.uniform(0.2, 0.9))
    t = ((ramp - ramp.min()) / (np.ptp(ramp) + 1e-6))[..., None]
    img = c0 * (1 - t) + c1 * t
    img = img + 0.18 * value_noise(rng, h, w, int(rng.integers(3, 10)), channels=3)

    for _ in range(int(rng.integers(8, 30))):
        color = hsv_color(rng.random(), rng.uniform(0.0, 0.7), rng.uniform(0.1, 1.0)).tolist()
        shape = rng.integers(0, 4)
        p = (int(rng.integers(-10, w + 10)), int(rng.integers(-10, h + 10)))
        if shape == 0:
            q = (p[0] + int(rng.integers(-40, 40)), p[1] + int(rng.integers(-40, 40)))
            cv2.rectangle(img, p, q, color, -1 if rng.random() < 0.7 else int(rng.integers(1, 4)))
        elif shape == 1:
            cv2.circle(img, p, int(rng.integers(3, 25)), color, -1 if rng.random() < 0.7 else int(rng.integers(1, 4)))
        elif shape == 2:
            q = (p[0] + int(rng.integers(-60, 60)), p[1] + int(rng.integers(-60, 60)))
            cv2.line(img, p, q, color, int(rng.integers(1, 6)))
        else:
            pts = (np.array(p) + rng.integers(-30, 30, (int(rng.integers(3, 7)), 2))).astype(np.int32)
            cv2.fillPoly(img, [pts], color)
        if rng.random() < 0.3:  # partial blur: some layers out of focus
            img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), rng.uniform(0.8, 2.5))

    img = img + rng.uniform(0.01, 0.05) * rng.standard_normal((h, w, 3)).astype(np.float32)
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), rng.uniform(0.5, 1.5))
    return np.clip(img, 0.0, 1.0).astype(np.float32)
