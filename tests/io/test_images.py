import cv2
import numpy as np
import pytest

from dran_lightning.io.images import read_image, resize_image, write_image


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
