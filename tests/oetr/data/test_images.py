"""The one checked image-file reader (:mod:`oetr.data.images`): one wording per failure, every command alike."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from oetr.data.images import ImageFileError, image_file_size, read_image_file


@pytest.fixture
def png(tmp_path):
    image = np.random.default_rng(0).integers(0, 128, (30, 40, 3), dtype=np.uint8)  # pixels PNG cannot squeeze
    image[0, 0] = (0, 0, 255)  # red in OpenCV's BGR
    path = tmp_path / "red.png"
    cv2.imwrite(str(path), image)
    return path


def test_an_image_file_is_read_in_either_colour_order(png):
    assert image_file_size(png) == (40, 30)
    assert read_image_file(png)[0, 0].tolist() == [255, 0, 0]
    assert read_image_file(png, color="bgr")[0, 0].tolist() == [0, 0, 255]


def test_each_failure_has_one_wording_naming_the_file(png, tmp_path):
    (tmp_path / "notes.png").write_text("not an image")
    damaged = tmp_path / "damaged.png"
    data = png.read_bytes()
    damaged.write_bytes(data[: len(data) // 2])  # the header kept, the pixel data cut
    (tmp_path / "folder.png").mkdir()
    cases = {
        tmp_path / "nowhere.png": "no such image file",
        tmp_path / "folder.png": "no such image file",
        tmp_path / "notes.png": "not a decodable image",
        damaged: "not a decodable image",
    }
    for path, problem in cases.items():
        with pytest.raises(ImageFileError) as raised:
            read_image_file(path)
        assert str(raised.value) == f"{path}: {problem}" and raised.value.path == path
    with pytest.raises(ImageFileError) as raised:
        image_file_size(png, max_pixels=1199)
    assert str(raised.value) == (f"{png}: 40x30 image: 1,200 pixels, above the limit of 1,199 (--max-pixels raises it)")
    assert image_file_size(damaged) == (40, 30)  # the header alone is fine: only decoding finds the damage
