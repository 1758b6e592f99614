"""Image and depth readers: what they return, and one clear error for each kind of bad file."""

from __future__ import annotations

import cv2
import h5py
import numpy as np
import pycolmap
import pytest

from datagen.errors import BadInputError
from datagen.io import check_depth, image_size, read_colmap_depth, read_depth_h5, read_image, write_image


def _jpeg(path, w=40, h=30):
    rgb = np.random.default_rng(0).integers(0, 255, (h, w, 3), dtype=np.uint8)
    write_image(path, rgb)
    return rgb


def test_image_size_from_headers(tmp_path):
    _jpeg(tmp_path / "a.jpg", 41, 29)
    write_image(tmp_path / "b.png", np.zeros((17, 23, 3), np.uint8))
    assert image_size(tmp_path / "a.jpg") == (41, 29)
    assert image_size(tmp_path / "b.png") == (23, 17)


def test_read_image_is_rgb(tmp_path):
    bgr = np.zeros((8, 8, 3), np.uint8)
    bgr[..., 2] = 255  # red in OpenCV's BGR order
    cv2.imwrite(str(tmp_path / "red.png"), bgr)
    rgb = read_image(tmp_path / "red.png")
    assert rgb.shape == (8, 8, 3) and rgb.dtype == np.uint8
    assert (rgb[..., 0] == 255).all() and (rgb[..., 2] == 0).all()


def test_grey_and_rgba_images_become_rgb(tmp_path):
    """A grey pixel is replicated to three channels; an alpha channel is dropped, the colour kept as stored
    (not blended with any background, whatever the alpha)."""
    grey = np.arange(30, dtype=np.uint8).reshape(5, 6) * 8
    cv2.imwrite(str(tmp_path / "grey.png"), grey)
    np.testing.assert_array_equal(read_image(tmp_path / "grey.png"), np.repeat(grey[..., None], 3, axis=2))
    bgra = np.zeros((5, 6, 4), np.uint8)
    bgra[..., :3] = (10, 20, 30)  # OpenCV's order: blue, green, red
    bgra[..., 3] = np.arange(6, dtype=np.uint8) * 51  # alpha 0 (transparent) to 255 (opaque) along each row
    cv2.imwrite(str(tmp_path / "rgba.png"), bgra)
    rgb = read_image(tmp_path / "rgba.png")
    assert rgb.shape == (5, 6, 3) and (rgb == np.array([30, 20, 10], np.uint8)).all()


@pytest.mark.parametrize(
    ("make", "reason"),
    [
        (lambda p: None, "missing-image"),
        (lambda p: p.write_bytes(b""), "bad-image"),
        (lambda p: p.write_bytes(b"this is not an image at all"), "bad-image"),
    ],
)
def test_bad_images(tmp_path, make, reason):
    path = tmp_path / "x.jpg"
    make(path)
    with pytest.raises(BadInputError) as err:
        read_image(path)
    assert err.value.reason == reason
    assert str(path) in str(err.value)


def test_truncated_jpeg(tmp_path):
    _jpeg(tmp_path / "full.jpg", 64, 48)
    data = (tmp_path / "full.jpg").read_bytes()
    (tmp_path / "cut.jpg").write_bytes(data[: len(data) // 2])
    with pytest.raises(BadInputError, match="truncated JPEG") as err:
        read_image(tmp_path / "cut.jpg")
    assert err.value.reason == "truncated-jpeg"


def test_image_size_mismatch(tmp_path):
    _jpeg(tmp_path / "a.jpg", 40, 30)
    with pytest.raises(BadInputError, match="40x30 but its camera says 30x40"):
        read_image(tmp_path / "a.jpg", expected_size=(30, 40))


def _h5(path, **datasets):
    with h5py.File(path, "w") as f:
        for k, v in datasets.items():
            f.create_dataset(k, data=v)


def _depth(h=30, w=40):
    return np.random.default_rng(1).uniform(1, 10, (h, w)).astype(np.float32)


def test_read_depth_h5(tmp_path):
    d = _depth()
    d[0, 0] = 0
    _h5(tmp_path / "d.h5", depth=d)
    out = read_depth_h5(tmp_path / "d.h5", expected_hw=(30, 40))
    assert out.dtype == np.float32 and np.array_equal(out, d)


@pytest.mark.parametrize(
    ("datasets", "reason", "message"),
    [
        ({"mask": _depth()}, "no-depth-dataset", "no 'depth' dataset \\(found: mask\\)"),
        ({"depth": np.where(_depth() > 5, 1.0, 0.0).astype(np.float32)}, "ordinal-depth", "ordinal"),
        ({"depth": np.where(_depth() > 5, np.nan, 2.0).astype(np.float32)}, "nonfinite-depth", "NaN/inf"),
        ({"depth": np.where(_depth() > 5, np.inf, 2.5).astype(np.float32)}, "nonfinite-depth", "NaN/inf"),
        ({"depth": -_depth()}, "negative-depth", "negative"),
        ({"depth": _depth(20, 40)}, "depth-size-mismatch", "depth is 40x20 but the image is 40x30"),
        ({"depth": np.zeros((30, 40), np.float32)}, "empty-depth", "no valid"),
        ({"depth": (_depth() * 100).astype(np.int32)}, "bad-depth", "floating point"),
    ],
)
def test_bad_depth_h5(tmp_path, datasets, reason, message):
    path = tmp_path / "bad.h5"
    _h5(path, **datasets)
    with pytest.raises(BadInputError, match=message) as err:
        read_depth_h5(path, expected_hw=(30, 40))
    assert err.value.reason == reason
    assert str(path) in str(err.value)


def test_depth_file_that_is_not_hdf5(tmp_path):
    (tmp_path / "x.h5").write_bytes(b"garbage")
    with pytest.raises(BadInputError, match="not a readable HDF5 file"):
        read_depth_h5(tmp_path / "x.h5")


def test_depth_with_few_fractional_values_is_not_taken_for_a_mask():
    """Two distinct values, as in a foreground/background mask: fractional ones are metric depth and come back
    unchanged (as ``(H, W)`` float32, a trailing channel dropped); the same map in whole numbers is a mask."""
    near = _depth() > 5
    depth = np.where(near, 2.25, 7.5).astype(np.float32)
    out = check_depth(depth[..., None].astype(np.float64), "d.h5", (30, 40))
    assert out.dtype == np.float32 and np.array_equal(out, depth)
    with pytest.raises(BadInputError, match="ordinal") as err:
        check_depth(np.where(near, 2.0, 7.0).astype(np.float32), "d.h5", (30, 40))
    assert err.value.reason == "ordinal-depth"


def test_colmap_depth_matches_pycolmap(tmp_path):
    d = _depth(7, 9)
    pycolmap.DepthMap.from_array(d, 0.0, 10.0).write(str(tmp_path / "a.jpg.geometric.bin"))
    out = read_colmap_depth(tmp_path / "a.jpg.geometric.bin", expected_hw=(7, 9))
    assert np.array_equal(out, d)


def test_corrupt_colmap_depth(tmp_path):
    (tmp_path / "bad.bin").write_bytes(b"9&7&1&" + b"\0" * 10)
    with pytest.raises(BadInputError, match="header says 9x7x1"):
        read_colmap_depth(tmp_path / "bad.bin")
    (tmp_path / "worse.bin").write_bytes(b"hello world")
    with pytest.raises(BadInputError, match="not a COLMAP depth map"):
        read_colmap_depth(tmp_path / "worse.bin")
