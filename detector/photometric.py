"""Camera-level appearance jitter for training: white balance, exposure, contrast, saturation, hue,
blur, sensor noise and JPEG compression.

These are the effects that differ between a renderer and a phone or robot camera, and between two
cameras, while the geometry (and so every annotation) stays unchanged. The scene-level
randomisation (fruit colours, light and hard shadows, backgrounds, foliage) lives in the renderer
(:mod:`eval.fruit_scenes`); this one is applied to every training image, real photos included.

:func:`jitter_appearance` draws a fixed number of random numbers from the generator it is given
whatever the outcome, so a sample's appearance is a pure function of its seed.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class PhotometricParams:
    """Ranges of the jitter (factors are multiplicative; probabilities in [0, 1])."""

    white_balance_sigma: float = 0.08  # per-channel gain exp(N(0, sigma))
    exposure: tuple[float, float] = (0.6, 1.5)  # brightness factor, log-uniform
    gamma: tuple[float, float] = (0.75, 1.35)  # tone curve x ** gamma, log-uniform
    contrast: tuple[float, float] = (0.7, 1.3)  # blend with the image mean
    saturation: tuple[float, float] = (0.6, 1.4)  # blend with the grey image
    hue_shift: float = 0.02  # hue shift in turns, uniform in [-h, h] (0.02 = 7 deg)
    blur_prob: float = 0.3
    blur_sigma: tuple[float, float] = (0.3, 1.3)  # Gaussian (defocus) blur, px
    motion_blur_prob: float = 0.1
    motion_blur_px: tuple[int, int] = (3, 7)  # length of a linear motion-blur kernel
    noise_prob: float = 0.7
    noise_sigma: tuple[float, float] = (0.0, 0.035)  # read noise + shot noise, fraction of full scale
    jpeg_prob: float = 0.5
    jpeg_quality: tuple[int, int] = (35, 95)


def _log_uniform(u: float, lo: float, hi: float) -> float:
    return float(np.exp(np.log(lo) + u * (np.log(hi) - np.log(lo))))


def _motion_kernel(length: int, angle: float) -> np.ndarray:
    k = np.zeros((length, length), np.float32)
    c = (length - 1) / 2.0
    d = np.array([np.cos(angle), np.sin(angle)])
    for t in np.linspace(-c, c, 2 * length):
        x, y = np.round(c + t * d).astype(int)
        k[y, x] = 1.0
    return k / k.sum()


def jitter_appearance(image: np.ndarray, rng: np.random.Generator,
                      params: PhotometricParams | None = None) -> np.ndarray:
    """A randomly re-photographed copy of an ``(H, W, 3)`` uint8 RGB image (same size and dtype)."""
    p = params or PhotometricParams()
    u = [float(x) for x in rng.random(16)]
    wb = np.exp(rng.normal(0.0, p.white_balance_sigma, 3)).astype(np.float32)
    img = image.astype(np.float32) / np.float32(255.0)
    # the scene's light and the camera's exposure act on linear intensities; the tone curve after
    img = img * wb * _log_uniform(u[0], *p.exposure)
    img = np.clip(img, 0.0, 1.0) ** _log_uniform(u[1], *p.gamma)
    contrast = p.contrast[0] + u[2] * (p.contrast[1] - p.contrast[0])
    img = img.mean() + contrast * (img - img.mean())
    grey = img.mean(axis=2, keepdims=True)
    sat = p.saturation[0] + u[3] * (p.saturation[1] - p.saturation[0])
    img = np.clip(grey + sat * (img - grey), 0.0, 1.0).astype(np.float32)
    if p.hue_shift > 0:
        hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)  # float32: H in degrees [0, 360)
        hsv[..., 0] = (hsv[..., 0] + 360.0 * p.hue_shift * (2 * u[4] - 1)) % 360.0
        img = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    if u[5] < p.blur_prob:
        sigma = p.blur_sigma[0] + u[6] * (p.blur_sigma[1] - p.blur_sigma[0])
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    if u[7] < p.motion_blur_prob:
        length = int(round(p.motion_blur_px[0] + u[8] * (p.motion_blur_px[1] - p.motion_blur_px[0])))
        img = cv2.filter2D(img, -1, _motion_kernel(max(2, length), np.pi * u[9]))
    noise = rng.standard_normal(img.shape).astype(np.float32)  # drawn always: fixed stream length
    if u[10] < p.noise_prob:
        sigma = p.noise_sigma[0] + u[11] * (p.noise_sigma[1] - p.noise_sigma[0])
        img = img + noise * sigma * np.sqrt(0.25 + np.clip(img, 0.0, 1.0))  # shot noise grows with intensity
    out = np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if u[12] < p.jpeg_prob:
        q = int(round(p.jpeg_quality[0] + u[13] * (p.jpeg_quality[1] - p.jpeg_quality[0])))
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(out, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, q])
        if ok:
            out = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    return out
