"""Image files in, pinhole images out: the one reader of image files (every command uses it) and the lens
undistortion applied before detection.

:func:`read_image_rgb` checks the header's size against a pixel limit before decoding (a 60000x60000 PNG
header is refused in microseconds, not after allocating 10 GB), decodes with OpenCV with the codec's own
stderr chatter (libpng's "IDAT: CRC error"...) captured and folded into the one-line
:class:`~quadric_slam.errors.InputError`, and never raises anything else for a bad file.

:func:`undistort_image` / :func:`distort_image` map between the raw image of a camera with OpenCV lens
distortion (``Camera.distortion``) and its pinhole image with the same ``K``.
"""
from __future__ import annotations

import contextlib
import os
import struct
import tempfile
from pathlib import Path

import cv2
import numpy as np

from quadric_slam.camera import Camera
from quadric_slam.errors import InputError

#: the largest image accepted (pixels): 16 384 x 16 384, above any phone or robot camera (12 MP is 4000x3000)
MAX_IMAGE_PIXELS = 16384 * 16384
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def header_size(data: bytes) -> tuple[int, int] | None:
    """``(width, height)`` from a PNG or JPEG header without decoding, or None for other formats (or
    a header too short to tell)."""
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 24 and data[12:16] == b"IHDR":
        w, h = struct.unpack(">II", data[16:24])
        return int(w), int(h)
    if data[:2] == b"\xff\xd8":
        i = 2
        while i + 9 <= len(data):
            if data[i] != 0xFF:
                return None
            marker = data[i + 1]
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
                i += 2
                continue
            (length,) = struct.unpack(">H", data[i + 2:i + 4])
            if marker in _JPEG_SOF:
                h, w = struct.unpack(">HH", data[i + 5:i + 9])
                return int(w), int(h)
            i += 2 + length
    return None


@contextlib.contextmanager
def _captured_stderr():
    """Redirect file descriptor 2 (where libpng / libjpeg write) to a temporary file; yields a callable
    returning what was written. Python-level ``sys.stderr`` writes are unaffected."""
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        saved = os.dup(2)
        try:
            os.dup2(tmp.fileno(), 2)
            yield lambda: (tmp.seek(0), tmp.read().decode("utf-8", "replace"))[1]
        finally:
            os.dup2(saved, 2)
            os.close(saved)


def decode_image_rgb(data: bytes, file: str, entry: str | None = None, field: str | None = None,
                     max_pixels: int = MAX_IMAGE_PIXELS) -> np.ndarray:
    """Decode image bytes to ``(H, W, 3)`` uint8 RGB; InputError (naming ``file``/``entry``/``field``) when the
    header claims more than ``max_pixels`` or the data does not decode."""
    if not data:
        raise InputError(file, entry, field, "is empty, not an image")
    size = header_size(data)
    if size is not None and (size[0] * size[1] > max_pixels or 0 in size):
        raise InputError(file, entry, field, f"the header says {size[0]}x{size[1]} pixels; images must have 1 to "
                         f"{max_pixels:,} pixels")
    with _captured_stderr() as codec_output:
        try:
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        except cv2.error as exc:  # e.g. OpenCV's own pixel limit for formats without a header check here
            img, why = None, str(exc).strip().splitlines()[-1]
        else:
            why = None
        chatter = " ".join(codec_output().split())
    if img is None:
        detail = "; ".join(x for x in (why, chatter) if x)
        raise InputError(file, entry, field, "cannot be decoded as an image" + (f" ({detail[:160]})" if detail else ""))
    if img.shape[0] * img.shape[1] > max_pixels:
        raise InputError(file, entry, field, f"is {img.shape[1]}x{img.shape[0]} pixels, more than {max_pixels:,}")
    return np.ascontiguousarray(img[:, :, ::-1])


def read_image_rgb(path: str | Path, file: str | None = None, entry: str | None = None, field: str | None = None,
                   max_pixels: int = MAX_IMAGE_PIXELS) -> np.ndarray:
    """Read an image file as ``(H, W, 3)`` uint8 RGB. Every problem (missing, unreadable, too large,
    corrupt) is an InputError naming ``file`` (default: the image's path), ``entry`` and ``field``."""
    where = str(path) if file is None else file
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise InputError(where, entry, field, f"no such image {str(path)!r}") from None
    except OSError as exc:
        raise InputError(where, entry, field, f"cannot read {str(path)!r} ({exc.strerror or exc})") from None
    return decode_image_rgb(data, where if file is not None else str(path), entry, field, max_pixels)


def undistort_image(image: np.ndarray, camera: Camera) -> np.ndarray:
    """The pinhole image of a raw ``image`` taken through ``camera``'s lens distortion, with the same
    ``K`` and size (OpenCV ``undistort``, bilinear; pixels that map outside the raw image are black).
    Returns ``image`` itself when the camera has no distortion."""
    if camera.distortion is None:
        return image
    return cv2.undistort(image, camera.K, camera.distortion, None, camera.K)


def distort_image(image: np.ndarray, camera: Camera) -> np.ndarray:
    """The raw image that a lens with ``camera.distortion`` takes of the pinhole ``image`` (same ``K`` and
    size): the inverse of :func:`undistort_image`, used to make distorted test scenes. Each raw pixel samples
    the pinhole image where OpenCV's ``undistortPoints`` sends it (bilinear)."""
    if camera.distortion is None:
        return image
    h, w = image.shape[:2]
    uv = np.stack(np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)), -1).reshape(-1, 1, 2)
    src = cv2.undistortPoints(uv, camera.K, camera.distortion, P=camera.K).reshape(h, w, 2).astype(np.float32)
    return cv2.remap(image, src[..., 0], src[..., 1], cv2.INTER_LINEAR)
