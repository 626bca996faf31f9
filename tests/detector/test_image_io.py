"""The one image reader (header size limit, codec chatter folded into one line) and lens undistortion."""
from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np
import pytest

from detector.image_io import (MAX_IMAGE_PIXELS, decode_image_rgb, distort_image, header_size, read_image_rgb,
                               undistort_image)
from quadric_slam.camera import Camera
from quadric_slam.colmap_io import save_colmap_text
from quadric_slam.errors import InputError
from quadric_slam.scene_io import load_poses
from eval.fusion_scenes import make_scene, render_image, write_scene


def _png(w: int, h: int) -> bytes:
    ok, buf = cv2.imencode(".png", np.zeros((h, w, 3), np.uint8))
    assert ok
    return buf.tobytes()


def _png_header_claiming(w: int, h: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    chunk = struct.pack(">I", len(ihdr)) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    return b"\x89PNG\r\n\x1a\n" + chunk + b"\x00" * 64


def test_header_size_of_png_and_jpeg():
    assert header_size(_png(37, 21)) == (37, 21)
    ok, jpg = cv2.imencode(".jpg", np.zeros((19, 43, 3), np.uint8))
    assert header_size(jpg.tobytes()) == (43, 19)
    assert header_size(b"BM not a png") is None
    assert decode_image_rgb(_png(37, 21), "x.png").shape == (21, 37, 3)


def test_a_huge_header_is_refused_before_decoding(tmp_path):
    p = tmp_path / "huge.png"
    p.write_bytes(_png_header_claiming(60000, 60000))
    with pytest.raises(InputError, match="60000x60000 pixels") as info:
        read_image_rgb(p)
    assert info.value.file == str(p)
    assert 60000 * 60000 > MAX_IMAGE_PIXELS


def test_a_corrupt_png_is_one_error_and_libpng_prints_nothing(tmp_path, capfd):
    data = bytearray(_png(64, 64))
    data[40:60] = b"\xff" * 20  # inside IDAT: a CRC / zlib error for libpng
    p = tmp_path / "bad.png"
    p.write_bytes(bytes(data))
    with pytest.raises(InputError, match="cannot be decoded"):
        read_image_rgb(p)
    out, err = capfd.readouterr()
    assert err == "" and out == ""


def test_missing_and_empty_files(tmp_path):
    with pytest.raises(InputError, match="no such image"):
        read_image_rgb(tmp_path / "nope.png")
    (tmp_path / "empty.png").write_bytes(b"")
    with pytest.raises(InputError, match="empty"):
        read_image_rgb(tmp_path / "empty.png", file="poses.json", entry="views[0]", field="image")


def test_undistortion_restores_the_pinhole_image():
    scene = make_scene(3, n_objects=6, n_views=1, width=320, height=240)
    name = next(iter(scene.cameras))
    pinhole = render_image(scene, name)
    cam = scene.cameras[name]
    lens = Camera(cam.K, cam.width, cam.height, cam.camera_to_world, distortion=np.array([-0.25, 0.08, 0.001, -0.001]))
    raw = distort_image(pinhole, lens)
    assert np.abs(raw.astype(int) - pinhole).mean() > 5  # the lens really bends the picture
    back = undistort_image(raw, lens)
    inner = (slice(30, -30), slice(40, -40))
    assert np.abs(back[inner].astype(int) - pinhole[inner]).mean() < 2.0
    assert undistort_image(pinhole, cam) is pinhole


def test_localize_undistorts_a_distorted_colmap_scene(tmp_path):
    """The images of an OPENCV camera are undistorted before use: localize logs and fuses the pinhole image."""
    from fusion.localize import read_images

    scene = make_scene(4, n_objects=5, n_views=3, width=320, height=240)
    d = write_scene(scene, tmp_path / "scene", images="rendered")
    import cv2

    lens = {n: Camera(c.K, c.width, c.height, c.camera_to_world, distortion=np.array([-0.2, 0.05, 0.0, 0.0]))
            for n, c in scene.cameras.items()}
    for n, c in lens.items():
        raw = distort_image(render_image(scene, n), c)
        cv2.imwrite(str(d / n), raw[:, :, ::-1])
    save_colmap_text(d / "sparse", lens)
    cams = load_poses(d / "sparse", d)
    assert all(c.distortion is not None for c in cams.values())
    images = read_images(d, cams, str(d / "sparse"))
    inner = (slice(30, -30), slice(40, -40))
    for n in cams:
        assert np.abs(images[n][inner].astype(int) - render_image(scene, n)[inner]).mean() < 2.0
