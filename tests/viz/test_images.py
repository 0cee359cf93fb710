import numpy as np
import pytest
import torch

from dran_lightning.viz.images import (
    confidence_to_heatmap,
    features_to_rgb,
    hstack_images,
    to_uint8_image,
)


def test_to_uint8_image_layouts():
    chw = torch.rand(3, 5, 7)
    hwc = to_uint8_image(chw)
    assert hwc.shape == (5, 7, 3) and hwc.dtype == np.uint8
    np.testing.assert_array_equal(hwc, to_uint8_image(chw.permute(1, 2, 0).numpy()))
    assert to_uint8_image(np.ones((4, 4))).max() == 255
    with pytest.raises(ValueError, match="colour channels"):
        to_uint8_image(np.zeros((4, 4, 5)))


def test_hstack_pads_to_the_tallest():
    out = hstack_images([np.zeros((4, 3, 3), np.uint8), np.full((6, 2, 3), 9, np.uint8)], gap=1)
    assert out.shape == (6, 6, 3)
    assert out[5, 4:].min() == 9 and out[5, :3].max() == 0


def test_features_to_rgb_joint_pca_is_consistent():
    rng = np.random.default_rng(0)
    fmap = rng.normal(size=(16, 8, 10)) * 0.01
    fmap[3, :, :5] += 1.0  # the dominant direction separates left and right halves
    rgb_a, rgb_b = features_to_rgb([fmap, torch.from_numpy(fmap[:, :, ::-1].copy())])
    assert rgb_a.shape == (8, 10, 3) and rgb_a.dtype == np.uint8
    left, right = rgb_a[:, :5].astype(float).mean((0, 1)), rgb_a[:, 5:].astype(float).mean((0, 1))
    assert np.abs(left - right).max() > 150
    # Same features give the same colours in both maps (one PCA for the pair).
    np.testing.assert_array_equal(rgb_a, rgb_b[:, ::-1])
    with pytest.raises(ValueError, match="same C"):
        features_to_rgb([fmap, fmap[:3]])


def test_confidence_heatmap_is_monotone_in_brightness():
    ramp = np.linspace(0, 1, 11)[None].repeat(2, 0)
    heat = confidence_to_heatmap(torch.from_numpy(ramp)[None])
    assert heat.shape == (2, 11, 3)
    brightness = heat[0].astype(float) @ np.array([0.299, 0.587, 0.114])
    assert np.all(np.diff(brightness) > 0)
    with pytest.raises(ValueError, match="vmax > vmin"):
        confidence_to_heatmap(ramp, vmin=1, vmax=1)
