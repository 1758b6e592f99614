"""Guided matching: exact crop/resize back-mapping, the resize rule, fallbacks, and what guidance buys."""

from __future__ import annotations

import numpy as np
import pytest
from matching_pairs import render_scale_pair, zoom_pair

from oetr.eval.metrics import aggregate, evaluate_pair
from oetr.geometry.boxes import scale_ratio
from oetr.geometry.cameras import PairGeometry
from oetr.guidance.matching import (
    FALLBACK_DEGENERATE,
    FALLBACK_FEW_MATCHES,
    GUIDED,
    PLAIN,
    Window,
    box_window,
    match_pair,
    plan_windows,
    widen_box,
)
from oetr.matchers import Matches, make_matcher


def _coordinates(width: int, height: int) -> np.ndarray:
    """A float image whose pixel (u, v) holds its own centre ``(u + 0.5, v + 0.5)`` (two channels)."""
    ys, xs = np.mgrid[0:height, 0:width] + 0.5
    return np.stack([xs, ys], -1).astype(np.float32)


@pytest.mark.parametrize(
    ("window", "tolerance"),
    [
        (Window(13, 7, 57, 41, 171, 123), 1e-4),  # upscaled about 3x (bilinear)
        (Window(20, 5, 150, 90, 50, 30), 1e-4),  # downscaled 3x (area averaging)
        (Window(0, 0, 160, 100, 160, 100), 0.0),  # crop only
        (Window(20, 5, 150, 90, 61, 37), 0.1),  # downscaled by non-integer factors, see below
    ],
)
def test_window_mapping_is_exact(window, tolerance):
    # Resampling an image of its own pixel coordinates: each output pixel must hold the original
    # coordinates that Window.to_image maps its centre to (borders excepted, where the resize
    # clamps). Bilinear interpolation and whole-pixel area averaging reproduce coordinates exactly;
    # area averaging over fractional pixels weighs each source pixel by its covered share as if
    # its value were spread evenly over it, which moves the content by up to a tenth of a source
    # pixel back and forth across the image, with no net offset.
    out = window.apply(_coordinates(200, 120))
    assert out.shape == (window.out_height, window.out_width, 2)
    ys, xs = np.mgrid[0 : window.out_height, 0 : window.out_width] + 0.5
    centres = np.stack([xs, ys], -1)[3:-3, 3:-3].reshape(-1, 2)
    error = out[3:-3, 3:-3].reshape(-1, 2) - window.to_image(centres)
    assert np.abs(error).max() <= tolerance + 1e-5
    assert np.abs(error.mean(0)).max() < 0.005
    np.testing.assert_allclose(window.from_image(window.to_image(centres)), centres, atol=1e-9)


def test_whole_window_resizes_to_the_long_side():
    assert Window.whole(1600, 1200, 640) == Window(0, 0, 1600, 1200, 640, 480)
    assert Window.whole(827, 1242, None) == Window(0, 0, 827, 1242, 827, 1242)
    np.testing.assert_allclose(Window.whole(1242, 827, 1000).scale, [1000 / 1242, 666 / 827])


def test_box_window_rounds_outwards_and_rejects_degenerate_boxes():
    assert box_window([10.2, 5.0, 50.7, 40.01], 100, 80) == Window(10, 5, 41, 36, 41, 36)
    assert box_window([-20, -5, 300, 90], 100, 80) == Window(0, 0, 100, 80, 100, 80)  # clipped
    for degenerate in (None, [10, 10, 15, 60], [np.nan, 0, 50, 50], [150, 0, 200, 50], [40, 40, 20, 60]):
        assert box_window(degenerate, 100, 80) is None


def test_plan_windows_follows_the_paper_resize_rule():
    # Plain: image 0 at 0.5, image 1 at 500/600. After that the overlaps are 200x150 and 83x62.5
    # pixels, so image 0 keeps its ratio and image 1 gets 500/600 times the Eq. 5 ratio 2.4 = 2.
    size0, size1 = (1000, 800), (600, 400)
    box0, box1 = np.array([100, 100, 500, 400.0]), np.array([50, 50, 150, 125.0])
    w0, w1 = plan_windows(size0, size1, box0, box1, long_side=500)
    eq5 = scale_ratio(box0 * 0.5, box1 * 500 / 600)
    assert eq5 == pytest.approx(2.4)
    np.testing.assert_allclose(w0.scale, 0.5)
    np.testing.assert_allclose(w1.scale, 500 / 600 * eq5)
    assert (w0.out_width, w0.out_height) == (w1.out_width, w1.out_height) == (200, 150)
    # Native resolution: the smaller overlap is enlarged by the Eq. 5 ratio itself.
    w0, w1 = plan_windows(size0, size1, box0, box1)
    np.testing.assert_allclose([w0.scale, w1.scale], [[1, 1], [4, 4]])


def test_plan_windows_caps_at_the_long_side_and_splits_aspect_disagreement():
    # Box 0 is 800x300, box 1 100x300: their aspect ratios differ 8 times, so uniform factors leave
    # both axes off by sqrt(8), the smallest Eq. 5 ratio possible. Enlarged to match, crop 1 would
    # be 679 px tall; the cap at long_side shrinks both crops alike.
    w0, w1 = plan_windows((800, 600), (800, 600), [0, 0, 800, 300], [300, 100, 400, 400], long_side=640)
    assert max(w0.out_width, w0.out_height, w1.out_width, w1.out_height) == 640
    np.testing.assert_allclose(w0.scale, 0.8 * 640 / (300 * 0.8 * np.sqrt(8)), rtol=2e-3)
    resized0 = np.array([0, 0, 800 * w0.scale[0], 300 * w0.scale[1]])
    resized1 = np.array([0, 0, 100 * w1.scale[0], 300 * w1.scale[1]])
    assert scale_ratio(resized0, resized1) == pytest.approx(np.sqrt(8), rel=0.01)
    assert plan_windows((800, 600), (800, 600), [0, 0, 800, 300], None) is None


class _GridMatcher:
    """Matches a fixed grid of points in whatever it is given, and records the sizes it saw."""

    def __init__(self, count: int = 25):
        self.count, self.seen = count, []

    def match(self, image0, image1) -> Matches:
        self.seen.append((image0.shape[:2], image1.shape[:2]))
        k = np.stack(np.meshgrid(np.arange(5) + 0.5, np.arange(5) + 0.5), -1).reshape(-1, 2)[: self.count]
        return Matches(k.copy(), k.copy(), np.repeat(np.arange(len(k))[:, None], 2, 1), np.ones(len(k)))


class _FewInCropsMatcher(_GridMatcher):
    """Three matches in small images (crops), all 25 in the whole images."""

    def match(self, image0, image1) -> Matches:
        self.count = 3 if image0.shape[0] < 400 else 25
        return super().match(image0, image1)


def test_match_pair_paths_and_back_mapping():
    image0, image1 = np.zeros((400, 600, 3), np.uint8), np.zeros((300, 200, 3), np.uint8)
    box0, box1 = [100, 50, 300, 250], [20, 30, 70, 80]
    matcher = _GridMatcher()
    plain = match_pair(matcher, image0, image1, long_side=300)
    assert plain.path == PLAIN and matcher.seen[-1] == ((200, 300), (300, 200))
    np.testing.assert_allclose(plain.matches.kpts0[-1], [4.5 * 2, 4.5 * 2])  # resized by 1/2

    guided = match_pair(matcher, image0, image1, box0, box1, long_side=300)
    assert guided.path == GUIDED and matcher.seen[-1] == ((100, 100), (100, 100))
    # Crop 0 is 200 px shrunk to 100 (plain ratio 1/2); crop 1 is 50 px enlarged to 100.
    np.testing.assert_allclose(guided.matches.kpts0[0], [100 + 0.5 * 2, 50 + 0.5 * 2])
    np.testing.assert_allclose(guided.matches.kpts1[0], [20 + 0.5 / 2, 30 + 0.5 / 2])

    assert match_pair(matcher, image0, image1, box0, [20, 30, 22, 80]).path == FALLBACK_DEGENERATE
    assert match_pair(matcher, image0, image1, box0, None).path == FALLBACK_DEGENERATE
    few = match_pair(_GridMatcher(count=3), image0, image1, box0, box1, min_matches=4)
    assert few.path == GUIDED  # plain matching finds no more
    few = match_pair(_FewInCropsMatcher(), image0, image1, box0, box1, min_matches=4)
    assert few.path == FALLBACK_FEW_MATCHES and few.windows[0] == Window.whole(600, 400) and len(few.matches) == 25


@pytest.mark.parametrize("factor", [2, 4])
def test_guided_sift_keypoints_land_on_the_true_correspondences(factor):
    image0, image1, offset = zoom_pair(1024, (320, 240), factor)
    box0 = np.r_[offset, offset + np.array([320, 240])] / factor
    sift = make_matcher("sift")
    for boxes in ((), (box0, [0, 0, 320, 240])):
        result = match_pair(sift, image0, image1, *boxes, min_matches=10)
        assert result.path == (GUIDED if boxes else PLAIN)
        error = factor * result.matches.mkpts0 - offset - result.matches.mkpts1
        good = np.linalg.norm(error, axis=1) < 1.5
        assert good.sum() >= 20
        # No systematic offset: a pixel-convention slip anywhere would show as >= 0.25 px here.
        assert np.abs(error[good].mean(0)).max() < 0.08
        # factor x image 0's error: 0.37 px at factor 4 with COLMAP's threshold, which keeps weak keypoints too
        assert np.median(np.linalg.norm(error[good], axis=1)) < 0.1 * factor + 0.05


@pytest.mark.slow
def test_guided_sift_beats_plain_sift_at_large_scale_ratios():
    results = {PLAIN: [], GUIDED: []}
    sift = make_matcher("sift")
    for seed in range(100, 106):
        pair = render_scale_pair(seed, distance_ratio=5.0)
        ratio = float(scale_ratio(pair.box0, pair.box1))
        assert ratio >= 3
        for path, boxes in ((PLAIN, ()), (GUIDED, (pair.box0, pair.box1))):
            m = match_pair(sift, pair.image0, pair.image1, *boxes).matches
            result = evaluate_pair(m.mkpts0, m.mkpts1, pair.geometry, len(m.kpts0), len(m.kpts1), scale_ratio=ratio)
            results[path].append(result)
    plain, guided = aggregate(results[PLAIN]), aggregate(results[GUIDED])
    assert guided["auc@10"] > plain["auc@10"] + 0.2
    assert guided["precision"] > plain["precision"]


# --- Real data (../shared/data; skipped when absent) ---------------------------------------------


def _warp(H, xy):
    p = np.c_[xy, np.ones(len(xy))] @ H.T
    return p[:, :2] / p[:, 2:]


def _homography_box(H, size_src, size_dst):
    """Tight box of the source pixels whose centre ``H`` maps inside the destination image."""
    from oetr.geometry.pinhole import pixel_centers

    xy = pixel_centers(*size_src).reshape(-1, 2)
    q = _warp(H, xy)
    kept = xy[(q[:, 0] >= 0) & (q[:, 0] < size_dst[0]) & (q[:, 1] >= 0) & (q[:, 1] < size_dst[1])]
    return np.r_[kept.min(0) - 0.5, kept.max(0) + 0.5]


@pytest.mark.shared_data
def test_graf_zoomed_guided_by_homography_boxes(shared_data):
    import cv2

    from datagen.io import read_image

    root = shared_data / "graf_homography"
    image0, image1, H = read_image(root / "img1.ppm"), read_image(root / "img2.ppm"), np.loadtxt(root / "H1to2p")
    # Zoom into a 240x180 window of img2, 3x: x' = 3 (H x - o); ground truth stays an exact homography.
    zoom, (ox, oy) = 3.0, (250, 200)
    image1 = cv2.resize(image1[oy : oy + 180, ox : ox + 240], (720, 540), interpolation=cv2.INTER_CUBIC)
    H = np.array([[zoom, 0, -zoom * ox], [0, zoom, -zoom * oy], [0, 0, 1]]) @ H
    box0, box1 = _homography_box(H, (800, 640), (720, 540)), _homography_box(np.linalg.inv(H), (720, 540), (800, 640))
    assert scale_ratio(box0, box1) > 2
    # Observed correct matches (< 3 px of img2) plain -> guided: SIFT 261 -> 297 (precision 0.90 -> 0.97),
    # ORB 248 -> 847 (0.34 -> 0.88).
    for name, gain in (("sift", 1.0), ("orb", 2.0)):
        matcher = make_matcher(name)
        correct = []
        for boxes in ((), (box0, box1)):
            result = match_pair(matcher, image0, image1, *boxes)
            m = result.matches
            correct.append(np.linalg.norm(_warp(H, m.mkpts0) - m.mkpts1, axis=1) < 3 * zoom)
        assert result.path == GUIDED
        assert correct[1].sum() > gain * correct[0].sum() and correct[1].mean() > correct[0].mean()


@pytest.mark.shared_data
def test_megadepth_sample_guided_by_depth_boxes(shared_data):
    from datagen.sources import open_source
    from datagen.training_pairs.overlap import PairScorer

    root = shared_data / "megadepth_sample"
    scene = open_source("megadepth", root, scene_info=root / "sample.npz", trust_pickle=True).load_scene("sample")
    names = [v.name for v in scene.views]
    i, j = names.index("5122787062_7ef463a806_o.jpg"), names.index("8583256543_96562c14f2_o.jpg")
    overlap = PairScorer(scene.views).score(i, j)
    v0, v1 = scene.views[i], scene.views[j]
    geometry = PairGeometry.from_views(v0.camera, v0.cam_from_world, v1.camera, v1.cam_from_world)
    sift = make_matcher("sift")
    results = []
    for boxes in ((), (overlap.box0, overlap.box1)):
        m = match_pair(sift, v0.load_image(), v1.load_image(), *boxes, long_side=640).matches
        results.append(evaluate_pair(m.mkpts0, m.mkpts1, geometry, len(m.kpts0), len(m.kpts1)))
    plain, guided = results
    # Observed plain -> guided (scale ratio 3.0): correct matches 191 -> 664, precision 0.88 -> 0.99,
    # matching score 0.10 -> 0.35, pose error 4.1 -> 0.4 degrees. (The pose error of a single pair
    # swings with RANSAC: at other long sides either may win; the matches do not.)
    assert guided.num_correct > 2 * plain.num_correct and guided.precision > plain.precision
    assert guided.error_pose < 2.0


def test_widen_box_grows_each_side_by_the_margin_and_stays_in_the_image():
    np.testing.assert_allclose(widen_box([100, 50, 200, 150], 0.1, 640, 480), [90, 40, 210, 160])
    np.testing.assert_allclose(widen_box([5, 0, 600, 470], 0.1, 640, 480), [0, 0, 640, 480])
    assert widen_box(None, 0.1, 640, 480) is None
    np.testing.assert_array_equal(widen_box([1, 2, 3, 4], 0.0, 640, 480), [1, 2, 3, 4])


def test_a_margin_turns_near_whole_boxes_into_plain_matching_windows():
    """Boxes covering 95 % of each side become the whole images: guidance then matches what plain matching
    does (the crop would only have thrown matches away)."""
    image0, image1, _ = zoom_pair()
    box0 = [8, 8, image0.shape[1] - 8, image0.shape[0] - 8]
    box1 = [6, 6, image1.shape[1] - 6, image1.shape[0] - 6]
    result = match_pair(make_matcher("sift"), image0, image1, box0, box1, box_margin=0.1)
    for window, image in zip(result.windows, (image0, image1), strict=True):
        assert (window.x0, window.y0, window.width, window.height) == (0, 0, image.shape[1], image.shape[0])
