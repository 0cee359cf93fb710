import numpy as np
import pytest
import torch
from dran_lightning.callbacks.drawing import (
    INLIER_RGB,
    LEVEL_RGB,
    OUTLIER_RGB,
    confidence_to_heatmap,
    draw_lm_trace,
    draw_matches,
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


def test_draw_matches_colours_inliers_and_outliers():
    q, ref = np.zeros((40, 50, 3)), np.zeros((30, 60, 3))
    p2d_q = np.array([[10.0, 10.0], [10.0, 30.0]])
    p2d_ref = np.array([[10.0, 10.0], [10.0, 25.0]])
    out = draw_matches(q, ref, p2d_q, p2d_ref, np.array([True, False]), gap=4)
    assert out.shape == (40, 50 + 4 + 60, 3)

    # The inlier goes horizontally along row 10 from x=10 to x=64: its middle is green.
    # Antialiased lines of width 1 reach 80-90 % of the colour: compare normalised colours.
    def hue(pixels):
        brightest = pixels.reshape(-1, 3)[pixels.reshape(-1, 3).sum(1).argmax()].astype(float)
        return brightest / brightest.max()

    np.testing.assert_allclose(hue(out[9:12, 37]), np.array(INLIER_RGB) / 220, atol=0.05)
    # The outlier runs from (10, 30) to (64, 25): red around its middle.
    np.testing.assert_allclose(hue(out[26:30, 35:40]), np.array(OUTLIER_RGB) / 230, atol=0.05)
    with pytest.raises(ValueError, match="equal lengths"):
        draw_matches(q, ref, p2d_q, p2d_ref[:1], np.array([True, False]))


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


def test_lm_trace_draws_each_level():
    errors = [np.geomspace(40, 8, 6), torch.linspace(8, 2, 6), np.geomspace(2, 0.3, 6)]
    image = draw_lm_trace(errors, levels=[2, 1, 0], size=(200, 300))
    assert image.shape == (200, 300, 3)
    pixels = image.reshape(-1, 3)
    for level in (0, 1, 2):
        assert (pixels == np.array(LEVEL_RGB[level])).all(1).sum() > 20
    with pytest.raises(ValueError, match="one non-empty error series"):
        draw_lm_trace(errors, levels=[2, 1])
