"""Resizing for the network: OpenCV's exact area resize for whole factors, halvings first for the others, and
the documented convention (a coordinate ``x`` maps to ``x * scale``) in both cases."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from oetr.model.inference import resize_long_side, resized_rgb, to_rgb


def smooth_texture(h: int, w: int, cells: int = 48, seed: int = 0) -> np.ndarray:
    """``(h, w, 3)`` uint8 random texture of about ``cells`` random values along its long side, smoothly
    interpolated."""
    rng = np.random.default_rng(seed)
    side = max(h, w) / cells
    base = rng.integers(0, 256, (round(h / side) + 1, round(w / side) + 1, 3), dtype=np.uint8)
    return cv2.resize(base, (w, h), interpolation=cv2.INTER_CUBIC)


@pytest.mark.parametrize(("size", "long_side"), [((768, 512), 384), ((1536, 1024), 384), ((3072, 2048), 384)])
def test_whole_factors_are_opencvs_area_resize(size, long_side):
    image = smooth_texture(size[1], size[0])
    resized, scale = resize_long_side(image, long_side)
    new = (long_side, long_side * size[1] // size[0])
    np.testing.assert_array_equal(resized, cv2.resize(image, new, interpolation=cv2.INTER_AREA))
    assert scale == (new[0] / size[0], new[1] / size[1])


@pytest.mark.parametrize(
    ("size", "long_side"), [((4000, 3000), 384), ((4000, 3000), 97), ((1296, 968), 384), ((1001, 751), 97)]
)
def test_other_factors_are_close_to_the_direct_area_resize(size, long_side):
    """Halving first widens the averaging window a little: on detail of 8 resized pixels, the images differ
    by about a grey level from OpenCV's area resize of the pixels kept."""
    image = smooth_texture(size[1], size[0], cells=long_side // 8)
    resized, (sx, sy) = resize_long_side(image, long_side)
    kept = image[: round(resized.shape[0] / sy), : round(resized.shape[1] / sx)]
    direct = cv2.resize(kept, resized.shape[1::-1], interpolation=cv2.INTER_AREA)
    assert resized.shape == direct.shape
    assert np.abs(resized.astype(float) - direct).mean() < 1.0


@pytest.mark.parametrize(
    ("size", "long_side", "kept"),
    [((4000, 3000), 384, (4000, 3000)), ((1001, 751), 97, (1000, 750)), ((751, 1001), 97, (750, 1000)),
     ((640, 480), 97, (640, 480)), ((1296, 968), 384, (1296, 968)), ((500, 300), 384, (500, 300))],
)  # fmt: skip
def test_scale_maps_coordinates_into_the_resized_image(size, long_side, kept):
    """A step edge at ``x`` lands at ``x * sx`` (areas are kept, so the white area after it measures where it
    is); when the halvings drop an odd last column or row, ``scale`` is that of the pixels kept."""
    w, h = size
    resized, (sx, sy) = resize_long_side(np.zeros((h, w, 3), np.uint8), long_side)
    assert (sx, sy) == pytest.approx((resized.shape[1] / kept[0], resized.shape[0] / kept[1]), rel=1e-12)
    for x in (0.31 * w, 0.5 * w, 0.77 * w):
        x = round(x)
        image = np.zeros((h, w, 3), np.uint8)
        image[:, x:] = 255
        resized, _ = resize_long_side(image, long_side)
        white = resized[resized.shape[0] // 2, :, 0].astype(float).sum() / 255  # resized px right of the edge
        assert resized.shape[1] - white == pytest.approx(x * sx, abs=0.02)
    for y in (0.4 * h, 0.61 * h):
        y = round(y)
        image = np.zeros((h, w, 3), np.uint8)
        image[y:] = 255
        resized, _ = resize_long_side(image, long_side)
        white = resized[:, resized.shape[1] // 2, 0].astype(float).sum() / 255
        assert resized.shape[0] - white == pytest.approx(y * sy, abs=0.02)


def test_unchanged_size_is_the_same_image():
    image = smooth_texture(288, 384)
    resized, scale = resize_long_side(image, 384)
    assert resized is image and scale == (1.0, 1.0)


@pytest.mark.parametrize("size", [(4000, 3000), (1296, 968), (384, 288)])
@pytest.mark.parametrize("kind", ["rgb", "bgr", "grey", "grey1", "rgba", "view"])
def test_converting_after_resizing_gives_the_pixels_of_resizing_after_converting(size, kind):
    """``resized_rgb`` resizes in the image's own channels (no copy of a whole photo) and converts after."""
    rgb = smooth_texture(size[1], size[0])
    image, color = {
        "rgb": (rgb, "rgb"),
        "bgr": (np.ascontiguousarray(rgb[..., ::-1]), "bgr"),
        "grey": (rgb[..., 1].copy(), "rgb"),
        "grey1": (rgb[..., 1:2].copy(), "rgb"),
        "rgba": (np.concatenate([rgb, rgb[..., :1]], axis=2), "rgb"),
        "view": (rgb[..., ::-1], "bgr"),  # negative strides
    }[kind]
    resized, scale = resized_rgb(image, 384, color)
    expected, expected_scale = resize_long_side(to_rgb(image, color), 384)
    np.testing.assert_array_equal(resized, expected)
    assert scale == expected_scale and resized.flags.c_contiguous and resized.shape[2] == 3
