import logging
import struct

import cv2
import numpy as np
import pytest

from dran_lightning.io.images import exif_orientation, read_image, resize_image, write_image


def _rgb(h=12, w=16):
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)


def test_read_image_is_rgb_float_in_unit_range(tmp_path):
    rgb = _rgb()
    path = tmp_path / "a.png"
    cv2.imwrite(str(path), rgb[..., ::-1])  # OpenCV writes BGR
    image = read_image(path)
    assert image.shape == (12, 16, 3) and image.dtype == np.float32
    np.testing.assert_allclose(image, rgb / 255.0, atol=1e-6)


def test_read_image_grayscale_and_16bit(tmp_path):
    gray16 = np.arange(12 * 16, dtype=np.uint16).reshape(12, 16) * 300
    path = tmp_path / "g.png"
    cv2.imwrite(str(path), gray16)
    image = read_image(path, grayscale=True)
    assert image.shape == (12, 16)
    np.testing.assert_allclose(image, gray16 / 65535.0, atol=1e-6)


def test_write_read_roundtrip(tmp_path):
    rgb = _rgb() / 255.0
    path = tmp_path / "sub" / "b.png"
    write_image(path, rgb)
    np.testing.assert_allclose(read_image(path), rgb, atol=1e-6)


def test_read_image_missing_file_names_path(tmp_path):
    path = tmp_path / "missing.png"
    with pytest.raises(FileNotFoundError, match=r"missing\.png"):
        read_image(path)


@pytest.mark.parametrize("content", [b"", b"not an image at all"])
def test_read_image_undecodable_names_path(tmp_path, content):
    path = tmp_path / "broken.png"
    path.write_bytes(content)
    with pytest.raises(ValueError, match=r"broken\.png"):
        read_image(path)


def test_resize_image_size_and_scale():
    image = np.ones((12, 16, 3), np.float32) * 0.5
    assert resize_image(image, size=(8, 6)).shape == (6, 8, 3)
    assert resize_image(image, scale=0.5).shape == (6, 8, 3)
    assert resize_image(image[..., :1], scale=(2.0, 1.0)).shape == (12, 32, 1)
    np.testing.assert_allclose(resize_image(image, scale=0.5), 0.5, atol=1e-6)
    with pytest.raises(ValueError, match="exactly one"):
        resize_image(image)
    with pytest.raises(ValueError, match="interpolation"):
        resize_image(image, scale=2.0, interpolation="bogus")


def with_exif_orientation(jpeg: bytes, orientation: int, order: str = "<") -> bytes:
    """JPEG bytes with an EXIF APP1 segment holding only an orientation tag."""
    mark = b"II" if order == "<" else b"MM"
    tiff = mark + struct.pack(order + "HI", 42, 8) + struct.pack(order + "H", 1)
    tiff += struct.pack(order + "HHIHH", 0x0112, 3, 1, orientation, 0) + struct.pack(order + "I", 0)
    app1 = b"\xff\xe1" + struct.pack(">H", 8 + len(tiff)) + b"Exif\0\0" + tiff
    return jpeg[:2] + app1 + jpeg[2:]


@pytest.mark.parametrize("order", ["<", ">"])
def test_exif_orientation_is_ignored_and_reported_once_per_folder(tmp_path, caplog, order):
    rgb = _rgb(12, 16)
    jpeg = cv2.imencode(".jpg", rgb[..., ::-1])[1].tobytes()
    for name in ("a.jpg", "b.jpg"):
        (tmp_path / name).write_bytes(with_exif_orientation(jpeg, 6, order))
    assert exif_orientation((tmp_path / "a.jpg").read_bytes()) == 6
    assert exif_orientation(jpeg) is None and exif_orientation(b"\x89PNG\r\n") is None
    with caplog.at_level(logging.WARNING):
        a, b = read_image(tmp_path / "a.jpg"), read_image(tmp_path / "b.jpg")
    # as stored (OpenCV alone would turn it to 16x12), as COLMAP reads it
    assert a.shape == b.shape == (12, 16, 3)
    assert read_image(tmp_path / "a.jpg", grayscale=True).shape == (12, 16)
    np.testing.assert_allclose(a, read_image(_write(tmp_path / "plain.jpg", jpeg)), atol=0)
    assert caplog.text.count("EXIF orientation 6") == 1


def _write(path, data: bytes):
    path.write_bytes(data)
    return path


@pytest.mark.parametrize("suffix", [".jpg", ".png", ".bmp"])
def test_image_size_from_the_header(tmp_path, suffix):
    from dran_lightning.io.images import image_size

    path = tmp_path / f"a{suffix}"
    write_image(path, np.random.default_rng(0).random((37, 53, 3)).astype(np.float32))
    assert image_size(path) == (53, 37)
    with pytest.raises(FileNotFoundError, match="image file not found"):
        image_size(tmp_path / "none.jpg")
    (tmp_path / "bad.jpg").write_bytes(b"\xff\xd8 not really")
    with pytest.raises(ValueError, match="cannot decode"):
        image_size(tmp_path / "bad.jpg")
