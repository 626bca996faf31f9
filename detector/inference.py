"""Inference API: run trained Ellipse R-CNN weights on RGB images.

>>> det = EllipseDetector.load()              # the shipped weights (DEFAULT_WEIGHTS)
>>> out = det.predict([image_rgb_uint8])      # one dict per image

Images of any size are resized so their longer side is the model's
``image_size`` (``cv2.resize``, aspect kept); the predictions are mapped back to
the input image exactly with the inverse of the resize map
(:func:`detector.augment.resize_affine`; the ellipse through its dual conic),
so every output is in the caller's pixels (OpenCV convention).
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from .augment import invert_affine, output_size, resize_affine, transform_ellipses
from .dataset import image_to_tensor
from .weights_io import build_model_from_weights

DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "fruit.safetensors"


def resolve_device(device: str | torch.device | None) -> torch.device:
    """``None`` -> CUDA when available, else CPU."""
    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def _check_image(img, k: int) -> np.ndarray:
    if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        desc = f"{type(img).__name__} {getattr(img, 'dtype', '')} {getattr(img, 'shape', '')}"
        raise ValueError(f"images[{k}]: expected an (H, W, 3) uint8 RGB array, got {desc}")
    return img


def _map_back(pred: dict, a_back: np.ndarray, score_thresh: float | None) -> dict:
    scores = pred["scores"].detach().float().cpu().numpy().astype(float)
    keep = np.ones(len(scores), bool) if score_thresh is None else scores >= score_thresh
    ellipses = pred["ellipses"].detach().float().cpu().numpy().astype(float)[keep]
    boxes = pred["boxes"].detach().float().cpu().numpy().astype(float)[keep]
    sx, sy = a_back[0, 0], a_back[1, 1]
    ell = transform_ellipses(ellipses, a_back) if len(ellipses) else np.zeros((0, 5))
    vis = boxes.copy()
    vis[:, [0, 2]] = boxes[:, [0, 2]] * sx + a_back[0, 2]
    vis[:, [1, 3]] = boxes[:, [1, 3]] * sy + a_back[1, 2]
    sig = pred.get("sigmas")
    if sig is not None:
        # centre sigmas scale per axis; axis sigmas by the mean scale (sx == sy up to rounding)
        sig = sig.detach().float().cpu().numpy().astype(float)[keep] * np.array([sx, sy, np.sqrt(sx * sy), np.sqrt(sx * sy), 1.0])
    return {"ellipses": ell, "scores": scores[keep], "visible_boxes": vis, "sigmas": sig}


class EllipseDetector:
    """A loaded Ellipse R-CNN in eval mode."""

    def __init__(self, model: torch.nn.Module, config, device: torch.device, metadata: dict | None = None,
                 weights_path: Path | None = None):
        self.model = model.eval()
        self.config = config
        self.device = device
        self.metadata = metadata or {}
        self.weights_path = weights_path

    @classmethod
    def load(cls, weights: str | Path | None = None, device: str | torch.device | None = None) -> "EllipseDetector":
        """Load ``weights`` (default :data:`DEFAULT_WEIGHTS`) and its JSON config; ``InputError`` when bad."""
        path = Path(weights) if weights is not None else DEFAULT_WEIGHTS
        dev = resolve_device(device)
        model, config, meta = build_model_from_weights(path, dev)
        return cls(model, config, dev, meta, path)

    @torch.no_grad()
    def predict(self, images: list[np.ndarray], batch_size: int = 8, score_thresh: float | None = None) -> list[dict]:
        """Detect objects in each ``(H, W, 3)`` uint8 RGB image.

        Returns per image a dict: ``ellipses`` (N, 5) whole objects, ``scores`` (N,),
        ``visible_boxes`` (N, 4) ``[x0, y0, x1, y1]``, ``sigmas`` (N, 5) 1-sigma of the
        ellipse parameters or None (model without the uncertainty head); pixels of
        the input image, highest score first. ``score_thresh`` filters on top of the
        model's own ``score_thresh``.
        """
        if isinstance(images, np.ndarray) and images.ndim == 3:
            images = [images]
        images = [_check_image(im, k) for k, im in enumerate(images)]
        out: list[dict] = []
        size = self.config.image_size
        for start in range(0, len(images), max(1, int(batch_size))):
            chunk = images[start:start + batch_size]
            tensors, backs = [], []
            for im in chunk:
                h, w = im.shape[:2]
                dw, dh = output_size(w, h, size)
                if (dw, dh) != (w, h):
                    interp = cv2.INTER_AREA if dw < w else cv2.INTER_LINEAR
                    im = cv2.resize(im, (dw, dh), interpolation=interp)
                tensors.append(image_to_tensor(im).to(self.device))
                backs.append(invert_affine(resize_affine(w, h, dw, dh)))
            preds = self.model(tensors)
            for pred, back in zip(preds, backs):
                d = _map_back(pred, back, score_thresh)
                order = np.argsort(-d["scores"], kind="stable")
                out.append({k: (None if v is None else v[order]) for k, v in d.items()})
        return out
