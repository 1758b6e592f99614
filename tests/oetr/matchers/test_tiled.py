"""Tiled extraction: the grid, ownership of keypoints (no duplicates, no seam gap), exact image
coordinates, the keypoint budget, small images untouched, and native-resolution matching of fine
texture that a resized image loses."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree
from weights_wheel import needs_weights

from oetr.matchers import ORB, SIFT, FeatureMatcher, Features, NearestNeighbour
from oetr.matchers.tiled import TILE_ALIGN, TiledExtractor, tile_grid


@dataclass
class DotExtractor:
    """Finds bright 2 x 2 dots exactly: keypoint = dot centre (COLMAP), score and 1-D descriptor = its
    brightness; keeps the ``max_keypoints`` brightest. Records ``(image shape, budget)`` of every call."""

    max_keypoints: int = 10**9
    with_scores: bool = True
    calls: list = field(default_factory=list)

    def with_budget(self, max_keypoints: int) -> DotExtractor:
        return replace(self, max_keypoints=max_keypoints)  # the same calls list: calls stay recorded

    def __call__(self, image: np.ndarray) -> Features:
        self.calls.append((image.shape, self.max_keypoints))
        gray = image[..., 0]
        _, _, stats, centroids = cv2.connectedComponentsWithStats((gray > 0).astype(np.uint8), connectivity=4)
        xy = centroids[1:] + 0.5  # OpenCV's pixel centres are integers
        brightness = np.array([gray[y, x] for x, y, *_ in stats[1:]], np.float32)
        order = np.argsort(-brightness, kind="stable")[: self.max_keypoints]
        xy, brightness = xy[order], brightness[order]
        return Features(xy, brightness[:, None], brightness if self.with_scores else None)


def dot_image(width: int, height: int, spacing: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A black RGB image with 2 x 2 dots of distinct brightness on a jittered grid, and their ``(N, 2)``
    COLMAP centres: a dot at pixels ``u, u + 1`` is centred at ``u + 1``."""
    rng = np.random.default_rng(seed)
    ys, xs = np.mgrid[4 : height - 4 : spacing, 4 : width - 4 : spacing]
    us = (xs + rng.integers(0, spacing - 6, xs.shape)).ravel()
    vs = (ys + rng.integers(0, spacing - 6, ys.shape)).ravel()
    keep = (us < width - 2) & (vs < height - 2)
    us, vs = us[keep], vs[keep]
    image = np.zeros((height, width, 3), np.uint8)
    brightness = rng.permutation(np.linspace(1, 255, len(us))).round().astype(np.uint8)
    for dy in (0, 1):
        for dx in (0, 1):
            image[vs + dy, us + dx] = brightness[:, None]
    return image, np.stack([us + 1.0, vs + 1.0], axis=1)


def _sorted_rows(a: np.ndarray) -> np.ndarray:
    return a[np.lexsort(a.T[::-1])]


def test_tile_grid_covers_the_image_with_aligned_overlapping_tiles_and_partitioning_cores():
    for width, height in [(5000, 3001), (2049, 700), (8192, 5460)]:
        tiles = tile_grid(width, height, 2048, 256)
        for t in tiles:
            assert t.x0 % TILE_ALIGN == 0 and t.y0 % TILE_ALIGN == 0
            assert 0 < t.x1 - t.x0 <= 2048 and 0 < t.y1 - t.y0 <= 2048 and t.x1 <= width and t.y1 <= height
            # overlaps of exactly 256 px; a core boundary in the middle of each
            assert t.cx0 == -np.inf or t.cx0 == t.x0 + 128
            assert t.cx1 == np.inf or t.x1 - t.cx1 == 128
            assert t.cy0 == -np.inf or t.cy0 == t.y0 + 128
            assert t.cy1 == np.inf or t.y1 - t.cy1 == 128
        assert max(t.x1 for t in tiles) == width and max(t.y1 for t in tiles) == height
        pixels = sum((t.x1 - t.x0) * (t.y1 - t.y0) for t in tiles)
        assert pixels < 1.35 * width * height  # the fewest tiles, no larger than they need be
        points = np.random.default_rng(0).uniform(0, [width, height], (20000, 2))
        owners = np.stack([t.owns(points) for t in tiles])
        np.testing.assert_array_equal(owners.sum(0), 1)  # each point in exactly one core
        assert sum(t.core_area(width, height) for t in tiles) == width * height
    assert len(tile_grid(2048, 1500, 2048, 256)) == 1
    with pytest.raises(ValueError, match="must exceed overlap"):
        tile_grid(4000, 4000, 256, 256)


def test_twenty_megapixel_image_every_dot_once_at_its_exact_position_one_tile_at_a_time():
    # A 20 MP drone frame (5472 x 3648) of 2 x 2 dots, some of them exactly on core boundaries.
    image, centres = dot_image(5472, 3648, 40)
    tiles = tile_grid(5472, 3648, 2048, 256)
    assert len(tiles) == 6
    on_seams = np.array([[tiles[0].cx1, 1000.0], [3000.0, tiles[0].cy1], [tiles[1].cx1, tiles[0].cy1]])
    for u, v in (on_seams - 1).astype(int):  # each alone in an 8 x 8 window
        image[v - 3 : v + 5, u - 3 : u + 5] = 0
        image[v : v + 2, u : u + 2] = 200
        centres = centres[np.abs(centres - (u + 1, v + 1)).max(1) > 5]
    centres = np.concatenate([centres, on_seams])
    extractor = DotExtractor()
    features = TiledExtractor(extractor, 2048, 256)(image)
    np.testing.assert_array_equal(_sorted_rows(features.keypoints), _sorted_rows(centres))  # exact, once each
    assert len(extractor.calls) == 6 and all(max(shape[:2]) <= 2048 for shape, _ in extractor.calls)
    np.testing.assert_array_equal(features.descriptors[:, 0], features.scores)  # kept aligned


def test_strongest_budget_keeps_the_brightest_dots_of_the_whole_image():
    image, _ = dot_image(3000, 2000, 30, seed=1)
    whole = DotExtractor(max_keypoints=500)(image)
    tiled = TiledExtractor(DotExtractor(max_keypoints=500), 1024, 256)(image)
    assert len(tiled.keypoints) == 500
    np.testing.assert_array_equal(np.sort(tiled.scores), np.sort(whole.scores))
    above = [f.keypoints[f.scores > whole.scores.min()] for f in (tiled, whole)]  # ties at the cut aside
    np.testing.assert_array_equal(*map(_sorted_rows, above))


@pytest.mark.parametrize("with_scores", [True, False])
def test_area_budget_shares_the_budget_by_core_area(with_scores):
    image, centres = dot_image(3000, 2000, 30, seed=2)
    extractor = DotExtractor(max_keypoints=700, with_scores=with_scores)
    tiled = TiledExtractor(extractor, 1024, 256, budget="area")
    features = tiled(image)
    tiles = tile_grid(3000, 2000, 1024, 256)
    assert len(features.keypoints) == 700  # the dots outnumber the budget in every tile
    per_tile = np.stack([t.owns(features.keypoints) for t in tiles]).sum(1)
    shares = np.array([700 * t.core_area(3000, 2000) / 6e6 for t in tiles])
    assert np.all((per_tile == np.floor(shares)) | (per_tile == np.ceil(shares)))
    # each tile asked for twice its area's share of the budget
    assert [budget for _, budget in extractor.calls] == [
        np.ceil(h * w * 1400 / 6e6) for (h, w, _), _ in extractor.calls
    ]
    assert set(map(tuple, features.keypoints)) <= set(map(tuple, centres))
    if not with_scores:
        assert features.scores is None
        with pytest.raises(ValueError, match="needs detection scores"):
            TiledExtractor(extractor, 1024, 256)(image)


def test_small_images_pass_through_unchanged():
    image, _ = dot_image(2048, 1200, 30)
    extractor = DotExtractor()
    features = TiledExtractor(extractor, 2048, 256)(image)
    assert extractor.calls == [(image.shape, 10**9)]
    direct = DotExtractor()(image)
    for a, b in zip((features.keypoints, features.descriptors, features.scores), vars(direct).values(), strict=True):
        assert a.tobytes() == b.tobytes()
    sift = SIFT(500)
    rgb = np.repeat(cv2.GaussianBlur(np.random.default_rng(0).random((300, 400)), (0, 0), 2)[..., None], 3, 2)
    rgb = (rgb * 255 / rgb.max()).astype(np.uint8)
    once, tiled = sift(rgb), TiledExtractor(sift)(rgb)
    assert once.keypoints.tobytes() == tiled.keypoints.tobytes()
    assert once.descriptors.tobytes() == tiled.descriptors.tobytes()


def test_with_budget_changes_only_the_budget():
    sift = SIFT(4096, contrast_threshold=0.02)
    small = sift.with_budget(10)
    assert (small.max_keypoints, small.contrast_threshold, sift.max_keypoints) == (10, 0.02, 4096)
    orb = ORB(300, scale_factor=1.3).with_budget(20)
    assert (orb.max_keypoints, orb.scale_factor) == (20, 1.3)
    image = texture(400, 300, (1.5, 3.0))
    assert 10 <= len(small(image).keypoints) < 20  # OpenCV keeps the ties at its cut (orientation twins)
    assert 0 < len(orb(image).keypoints) <= 20
    tiled = TiledExtractor(sift, 1024, 128, "area").with_budget(99)
    assert (tiled.max_keypoints, tiled.tile_size, tiled.overlap, tiled.budget) == (99, 1024, 128, "area")


@needs_weights
def test_disk_with_budget_shares_the_network():
    from oetr.matchers.learned import DISK

    disk = DISK(2048, device="cpu")
    small = disk.with_budget(64)
    assert small.model is disk.model and (small.max_keypoints, disk.max_keypoints) == (64, 2048)


# SIFT on real texture: a 1536 x 1024 image in 768-px tiles (3 x 2), against SIFT on the whole image.


def texture(width: int, height: int, sigmas: tuple[float, ...], seed: int = 0) -> np.ndarray:
    """RGB uint8 noise texture: white noise band-passed as ``G(s) - G(3 s)`` for each ``s`` in ``sigmas``
    (pixels), summed, so it holds detail at those scales only."""
    noise = np.random.default_rng(seed).standard_normal((height, width)).astype(np.float32)
    gray = sum(cv2.GaussianBlur(noise, (0, 0), s) - cv2.GaussianBlur(noise, (0, 0), 3 * s) for s in sigmas)
    gray = np.clip(128 + gray * (60 / gray.std()), 0, 255).astype(np.uint8)
    return np.repeat(gray[..., None], 3, axis=2)


@pytest.fixture(scope="module")
def textured():
    image = texture(1536, 1024, (3.0, 6.0))
    return image, SIFT(10**6)(image)


def _found_in(a: Features, b: Features) -> np.ndarray:
    """``(len(a),)`` bool: whether ``b`` has each keypoint of ``a`` (within 0.001 px) with its descriptor."""
    distances, nearest = cKDTree(b.keypoints).query(a.keypoints, k=4)  # orientation twins share a position
    same_descriptor = np.abs(b.descriptors[nearest] - a.descriptors[:, None]).max(-1) < 0.1
    return ((distances < 1e-3) & same_descriptor).any(1)


def test_tiled_sift_finds_the_whole_images_keypoints_and_descriptors(textured):
    image, whole = textured
    tiles = tile_grid(1536, 1024, 768, 256)
    assert len(tiles) == 6
    tiled = TiledExtractor(SIFT(10**6), 768, 256)(image)
    # This texture has no keypoint larger than the margin: SIFT on tiles is SIFT on the whole image,
    # keypoint for keypoint (positions to float32 precision), descriptors and all: nothing
    # duplicated, nothing lost at the seams, coordinates shifted exactly. (A descriptor may differ
    # where float32 rounding of a position moves a sample across a histogram bin: 1 in 10000 or so.)
    assert len(tiled.keypoints) == len(whole.keypoints) > 10000
    for a, b in ((tiled, whole), (whole, tiled)):
        assert cKDTree(b.keypoints).query(a.keypoints)[0].max() < 1e-3
        assert _found_in(a, b).mean() > 0.999
    seams = np.array([t.cx1 for t in tiles[:2]])
    near = np.abs(tiled.keypoints[:, :1] - seams).min(1) < 8
    assert near.sum() > 200  # and these too come out once, as in the whole image


def test_tiled_sift_budget_keeps_the_whole_images_strongest(textured):
    image, whole = textured
    tiled = TiledExtractor(SIFT(2000), 768, 256)(image)
    assert len(tiled.keypoints) == 2000
    strongest = np.sort(whole.scores)[::-1][:2000]
    np.testing.assert_array_equal(np.sort(tiled.scores)[::-1], strongest)


@pytest.mark.parametrize("centre", [(1100.25, 700.75), (576.0, 512.0), (1024.5, 300.0)])
def test_tiled_sift_blob_at_a_known_colmap_position(centre):
    # A dark Gaussian blob centred at a known COLMAP point, in a tile's interior, on a seam corner, on a seam.
    assert [(t.cx1, t.cy1) for t in tile_grid(1536, 1024, 768, 256)[:2]] == [(576, 512), (1024, 512)]
    ys, xs = np.mgrid[0:1024, 0:1536] + 0.5
    blob = 255 - 200 * np.exp(-((xs - centre[0]) ** 2 + (ys - centre[1]) ** 2) / (2 * 5.0**2))
    image = np.repeat(blob[..., None], 3, axis=2).round().astype(np.uint8)
    keypoints = TiledExtractor(SIFT(), 768, 256)(image).keypoints
    near = np.linalg.norm(keypoints - centre, axis=1) < 3
    assert near.any() and np.linalg.norm(keypoints[near] - centre, axis=1).max() < 0.06
    assert len(np.unique(keypoints[near], axis=0)) == 1  # once, from one tile


def test_native_tiled_matching_resolves_fine_texture_a_resized_image_loses():
    # Texture at 1-3 px only, under a homography known in COLMAP coordinates. Resized 4x (as a
    # 4096-px photo is to 1024 px), it averages out; in native tiles it matches to a few hundredths
    # of a pixel.
    width, height = 1536, 1152
    image0 = texture(width, height, (1.0,), seed=3)
    angle, scale = np.deg2rad(2.0), 1.03
    homography = np.array(
        [
            [scale * np.cos(angle), -scale * np.sin(angle), 17.3],
            [scale * np.sin(angle), scale * np.cos(angle), -11.6],
            [0, 0, 1],
        ]
    )
    half = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1]])  # COLMAP = OpenCV + 0.5
    image1 = cv2.warpPerspective(
        image0, np.linalg.inv(half) @ homography @ half, (width, height), flags=cv2.INTER_CUBIC
    )

    def errors(matches, factor=1.0):
        p0 = np.c_[matches.mkpts0 * factor, np.ones(len(matches))] @ homography.T
        return np.linalg.norm(p0[:, :2] / p0[:, 2:] - matches.mkpts1 * factor, axis=1)

    nn = NearestNeighbour("l2", 0.8)
    native = FeatureMatcher(TiledExtractor(SIFT(4096), 1024, 256), nn).match(image0, image1)
    native_errors = errors(native)
    assert (native_errors < 0.5).sum() > 2000 and np.median(native_errors) < 0.1
    small0, small1 = (cv2.resize(i, (384, 288), interpolation=cv2.INTER_AREA) for i in (image0, image1))
    resized = FeatureMatcher(SIFT(4096), nn).match(small0, small1)
    assert (errors(resized, 4.0) < 0.5).sum() < 0.02 * (native_errors < 0.5).sum()
