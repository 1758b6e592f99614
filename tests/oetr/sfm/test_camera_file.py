"""Known intrinsics for ``oetr reconstruct --cameras`` (:mod:`oetr.sfm.camera_file`): both forms read to the
right matrices, and every malformed file is refused in one message naming the file (and line)."""

from __future__ import annotations

import numpy as np
import pytest

from oetr.sfm.camera_file import read_cameras

SIZES = {"a.jpg": (640, 480), "sub/b.jpg": (640, 480)}


def test_lines_in_hlocs_format_give_each_image_its_camera(tmp_path):
    path = tmp_path / "cameras.txt"
    path.write_text(
        "# name MODEL W H params\n"
        "a.jpg SIMPLE_PINHOLE 640 480 500 320 240\n"
        "sub/b.jpg PINHOLE 640 480 510 520 321.5 239.5  # a comment\n"
        "other.jpg PINHOLE 10 10 1 1 5 5\n"
    )
    cameras = read_cameras(path, SIZES)
    assert list(cameras) == ["a.jpg", "sub/b.jpg"]
    np.testing.assert_array_equal(cameras["a.jpg"].K, [[500, 0, 320], [0, 500, 240], [0, 0, 1]])
    np.testing.assert_array_equal(cameras["sub/b.jpg"].K, [[510, 0, 321.5], [0, 520, 239.5], [0, 0, 1]])
    assert cameras["sub/b.jpg"].size == (640, 480)


def test_one_matrix_is_every_images_camera(tmp_path):
    path = tmp_path / "K.txt"
    path.write_text("2759.48 0 1520.69\n0 2764.16 1006.81\n0 0 1\n")  # Strecha's fountain-P11
    sizes = dict.fromkeys(SIZES, (3072, 2048))
    cameras = read_cameras(path, sizes)
    assert set(cameras) == set(SIZES) and cameras["a.jpg"].size == (3072, 2048)
    np.testing.assert_allclose(cameras["a.jpg"].K[:2], [[2759.48, 0, 1520.69], [0, 2764.16, 1006.81]])


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("a.jpg SIMPLE_RADIAL 640 480 500 320 240 0.1\n", "{path}:1: camera model SIMPLE_RADIAL: only SIMPLE_PINHOLE"),
        ("a.jpg PINHOLE 640 480 500 320 240\n", "{path}:1: PINHOLE takes 4 parameters, got 3"),
        ("a.jpg PINHOLE 640 480 x 500 320 240\n", "{path}:1: not numbers"),
        ("a.jpg PINHOLE 640 480 -5 500 320 240\n", "{path}:1: focal lengths -5, 500 px: each must be in [32, 64000]"),
        ("a.jpg PINHOLE 640 0 500 500 320 240\n", "{path}:1: image size 640x0: each side must be in [1, 65535] px"),
        ("a.jpg PINHOLE 65536 480 500 500 320 240\n", "{path}:1: image size 65536x480: each side must be in"),
        ("a.jpg SIMPLE_PINHOLE 640 480 1e9 320 240\n", "{path}:1: focal lengths 1e+09, 1e+09 px: each must be in"),
        ("a.jpg SIMPLE_PINHOLE 640 480 nan 320 240\n", "{path}:1: not a pinhole intrinsics matrix"),
        ("a.jpg PINHOLE 640 480 500 500 1e6 240\n", "{path}:1: principal point (1e+06, 240) px: beyond one image"),
        ("a.jpg PINHOLE 640 480 500 500 320 -481\n", "{path}:1: principal point (320, -481) px: beyond one image"),
        (
            "a.jpg PINHOLE 640 480 500 500 320 240\n# again\na.jpg PINHOLE 640 480 900 900 320 240\n",
            "{path}:3: a second camera for a.jpg (the first is {path}:1)",
        ),
        ("a.jpg PINHOLE\n", "{path}:1: expected 'name MODEL WIDTH HEIGHT params...'"),
        ("a.jpg PINHOLE 640 480 500 500 320 240\n", "{path}: no camera for 1 image(s), e.g. sub/b.jpg"),
        (
            "a.jpg PINHOLE 640 480 500 500 320 240\nsub/b.jpg PINHOLE 320 240 500 500 160 120\n",
            "{path}: the camera of sub/b.jpg is 320x240, the image 640x480",
        ),
        ("1 0 0\n0 1 0\n0 0 0\n", "{path}: not a pinhole intrinsics matrix"),
        ("500 3 320\n0 500 240\n0 0 1\n", "{path}: not a pinhole intrinsics matrix (finite numbers, no skew"),
        ("500 0 320\n0 500 5000\n0 0 1\n", "{path}: principal point (320, 5000) px: beyond one image size"),
        ("0.5 0 320\n0 0.5 240\n0 0 1\n", "{path}: focal lengths 0.5, 0.5 px: each must be in [32, 64000] px"),
    ],
)
def test_malformed_files_are_refused_naming_the_file(tmp_path, text, message):
    path = tmp_path / "cameras.txt"
    path.write_text(text)
    with pytest.raises(ValueError) as e:
        read_cameras(path, SIZES)
    assert str(e.value).startswith(message.format(path=path)), str(e.value)


def test_a_matrix_of_larger_images_is_refused(tmp_path):
    path = tmp_path / "K.txt"
    path.write_text("2759.48 0 1520.69\n0 2764.16 1006.81\n0 0 1\n")  # 3072 x 2048 images' camera
    with pytest.raises(ValueError, match=r"K.txt: principal point \(1520.69, 1006.81\) px: beyond one image size"):
        read_cameras(path, SIZES)


def test_the_bounds_are_inclusive(tmp_path):
    path = tmp_path / "cameras.txt"
    path.write_text("a.jpg PINHOLE 640 480 32 64000 -640 960\nsub/b.jpg PINHOLE 640 480 64000 32 1280 -480\n")
    assert read_cameras(path, SIZES)["a.jpg"].pinhole_params == [32, 64000, -640, 960]


def test_one_matrix_for_images_of_several_sizes_is_refused(tmp_path):
    path = tmp_path / "K.txt"
    path.write_text("500 0 320 0 500 240 0 0 1")
    with pytest.raises(ValueError, match="one matrix for images of several sizes"):
        read_cameras(path, {"a.jpg": (640, 480), "b.jpg": (480, 640)})


def test_an_unreadable_file_is_named(tmp_path):
    with pytest.raises(ValueError, match=f"{tmp_path / 'none.txt'}: cannot read the cameras file"):
        read_cameras(tmp_path / "none.txt", SIZES)
    (tmp_path / "bin.txt").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(ValueError, match="cannot read the cameras file"):
        read_cameras(tmp_path / "bin.txt", SIZES)
