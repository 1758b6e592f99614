"""``oetr match`` on a photo too large to detect whole: at ``--long-side native`` its keypoints are detected tile
by tile (``--tile-size``) and keep the fine detail that resizing it to 1024 px loses (generated pair, exact
homography)."""

from __future__ import annotations

import cv2
import numpy as np

from oetr.cli.main import main
from oetr.hloc.io import read_colmap_keypoints, read_matches

WIDTH, HEIGHT = 3072, 2048
HOMOGRAPHY = np.array([[1.02, -0.03, 21.4], [0.03, 1.02, -13.7], [0.0, 0.0, 1.0]])  # COLMAP pixels, 0 -> 1


def fine_texture(seed: int = 0) -> np.ndarray:
    """Grey band-passed noise with detail at 1.2 px only: it averages out when the photo is shrunk 3x."""
    noise = np.random.default_rng(seed).standard_normal((HEIGHT, WIDTH)).astype(np.float32)
    gray = cv2.GaussianBlur(noise, (0, 0), 1.2) - cv2.GaussianBlur(noise, (0, 0), 3.6)
    return np.clip(128 + gray * (60 / gray.std()), 0, 255).astype(np.uint8)


def correct_matches(out) -> int:
    """Matches of the pair within 0.5 px of where the homography puts them."""
    kpts0, kpts1 = (
        read_colmap_keypoints(out / "features.h5", "0.png"),
        read_colmap_keypoints(out / "features.h5", "1.png"),
    )
    matches, _ = read_matches(out / "matches.h5", "0.png", "1.png")
    p = np.c_[kpts0[matches[:, 0]], np.ones(len(matches))] @ HOMOGRAPHY.T
    return int((np.linalg.norm(p[:, :2] / p[:, 2:] - kpts1[matches[:, 1]], axis=1) < 0.5).sum())


def test_a_large_pair_at_native_size_is_matched_tile_by_tile_with_its_fine_detail(tmp_path):
    image0 = fine_texture()
    half = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1]])  # COLMAP = OpenCV + 0.5
    image1 = cv2.warpPerspective(
        image0, np.linalg.inv(half) @ HOMOGRAPHY @ half, (WIDTH, HEIGHT), flags=cv2.INTER_CUBIC
    )
    images = tmp_path / "images"
    images.mkdir()
    for name, image in (("0.png", image0), ("1.png", image1)):
        cv2.imwrite(str(images / name), image)
    (tmp_path / "pairs.txt").write_text("0.png 1.png\n")
    base = ["match", "--images", str(images), "--pairs", str(tmp_path / "pairs.txt"), "--overlap", "none", "-q"]
    assert main([*base, "--out", str(tmp_path / "native"), "--long-side", "native", "--tile-size", "1024"]) == 0
    assert main([*base, "--out", str(tmp_path / "resized"), "--long-side", "1024"]) == 0
    native, resized = correct_matches(tmp_path / "native"), correct_matches(tmp_path / "resized")
    assert native > 1000 and native > 10 * resized, (native, resized)
