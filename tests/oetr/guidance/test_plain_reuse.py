"""The guided pass on the plain pass's keypoints (:mod:`oetr.guidance.plain_reuse`): which image is served by
them, in which pixels, that a cached plain result gives the same matches, and that a zoomed pair still verifies
as it does with both crops detected."""

from __future__ import annotations

import cv2
import numpy as np
from test_shared_keypoints import FirstMatches, GridExtractor

from oetr.guidance.check import GUIDED, GuidanceCheck, checked_match
from oetr.guidance.matching import Window, match_windows, whole_windows
from oetr.guidance.plain_reuse import keeps_plain_resolution, match_on_plain
from oetr.matchers import FeatureMatcher, Matches, make_matcher


def test_a_window_keeps_plain_resolution_to_the_pixel():
    plain = Window.whole(1280, 960, 640)  # shown at half size
    assert keeps_plain_resolution(Window(100, 50, 401, 301, 200, 150), plain)  # plain's ratio, sizes rounded
    assert keeps_plain_resolution(Window(0, 0, 1280, 960, 640, 480), plain)
    assert not keeps_plain_resolution(Window(100, 50, 400, 300, 210, 158), plain)  # 1.05x
    assert not keeps_plain_resolution(Window(0, 0, 1280, 960, 600, 450), plain)  # shrunk by the long-side cap


def _grid_matcher() -> tuple[FeatureMatcher, GridExtractor, FirstMatches]:
    extractor, matcher = GridExtractor(), FirstMatches()
    return FeatureMatcher(extractor, matcher), extractor, matcher


def test_the_window_at_plain_resolution_matches_plains_keypoints_in_window_pixels():
    image0, image1 = np.zeros((240, 320, 3), np.uint8), np.zeros((200, 300, 3), np.uint8)
    plain_windows = whole_windows(image0, image1, 160)  # 160 x 120 and 160 x 107
    features, extractor, seen = _grid_matcher()
    plain = match_windows(features, image0, image1, plain_windows)
    windows = (Window(40, 20, 120, 100, 60, 50), Window(30, 10, 150, 120, 150, 120))  # plain's ratio; enlarged
    extractor.calls.clear()
    m = match_on_plain(features, image0, image1, windows, plain, plain_windows)
    assert extractor.calls == [(10_000, 150, 120)]  # only the enlarged crop was detected
    f0, f1, size0, size1 = seen.seen[-1]
    inside = windows[0].holds(plain.kpts0)
    np.testing.assert_array_equal(m.kpts0, plain.kpts0[inside])  # plain's coordinates, to the bit
    np.testing.assert_allclose(f0.keypoints, (plain.kpts0[inside] - (40, 20)) * 0.5)  # window pixels, half size
    assert size0 == (60, 50) and size1 == (150, 120)
    np.testing.assert_allclose(m.kpts1, f1.keypoints + np.array([30, 10]))  # the crop's, at its native resolution
    assert len(m.kpts0) == 15 * 12  # plain's grid, x = 1 + 8k in [40, 160) and y = 1 + 8k in [20, 120)


def test_a_cached_plain_result_gives_the_same_guided_matches():
    rng = np.random.default_rng(0)
    image = cv2.GaussianBlur(rng.integers(0, 255, (480, 640), np.uint8), (0, 0), 1.5)
    image0 = cv2.cvtColor(cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX), cv2.COLOR_GRAY2RGB)
    image1 = cv2.resize(image0[120:360, 160:480], (640, 480), interpolation=cv2.INTER_LINEAR)
    sift = make_matcher("sift", max_keypoints=1024)
    plain_windows = whole_windows(image0, image1, 640)
    plain = match_windows(sift, image0, image1, plain_windows)
    cached = Matches(plain.kpts0, plain.kpts1, plain.matches, plain.scores)  # what a cache entry holds
    windows = (Window(160, 120, 320, 240, 320, 240), Window(0, 0, 640, 480, 640, 480))  # both at plain's ratio
    fresh, again = (match_on_plain(sift, image0, image1, windows, p, plain_windows) for p in (plain, cached))
    for name in ("kpts0", "kpts1", "matches", "scores"):
        np.testing.assert_array_equal(getattr(fresh, name), getattr(again, name))


class CropsOnly:
    """A matcher that is not a FeatureMatcher: it sees the crops."""

    def __init__(self):
        self.shapes = []

    def match(self, image0, image1) -> Matches:
        self.shapes.append((image0.shape, image1.shape))
        return Matches(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2), np.int64), np.zeros(0))


def test_other_matchers_and_enlarged_windows_match_the_crops():
    image = np.zeros((240, 320, 3), np.uint8)
    plain_windows = whole_windows(image, image, 160)
    plain = Matches(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2), np.int64), np.zeros(0))
    windows = (Window(40, 20, 120, 100, 60, 50), Window(0, 0, 160, 120, 160, 120))
    crops = CropsOnly()
    match_on_plain(crops, image, image, windows, plain, plain_windows)
    assert crops.shapes == [((50, 60, 3), (120, 160, 3))]
    features, extractor, _ = _grid_matcher()
    enlarged = (Window(40, 20, 120, 100, 120, 100), Window(0, 0, 160, 120, 160, 120))  # 2x, 2x
    m = match_on_plain(features, image, image, enlarged, plain, plain_windows)
    assert extractor.calls == [(10_000, 120, 100), (10_000, 160, 120)]
    np.testing.assert_array_equal(m.kpts0, match_windows(features, image, image, enlarged).kpts0)


def test_a_zoomed_pair_verifies_on_plains_keypoints_as_on_both_crops():
    """Image 1 is the centre of image 0 at 2x (exact ground truth), its box the left 80 %: image 1's crop keeps
    plain's ratio, image 0's is enlarged 2x. With plain's keypoints for image 1, the guided result is chosen and
    finds about as many correct matches as with both crops detected."""
    rng = np.random.default_rng(3)
    image = cv2.GaussianBlur(rng.integers(0, 255, (960, 1280), np.uint8), (0, 0), 3)
    image0 = cv2.cvtColor(cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX), cv2.COLOR_GRAY2RGB)
    image1 = cv2.resize(image0[240:720, 320:960], (1280, 960), interpolation=cv2.INTER_LINEAR)  # zoom 2
    boxes = (np.array([320.0, 240, 832, 720]), np.array([0.0, 0, 1024, 960]))
    sift = make_matcher("sift", max_keypoints=1024)
    plain = match_windows(sift, image0, image1, whole_windows(image0, image1, 320))
    correct = {}
    for reuse_plain in (True, False):
        check = GuidanceCheck(plain_enough=0, reuse_plain=reuse_plain)
        result, _ = checked_match(sift, image0, image1, lambda: boxes, check, long_side=320)
        assert result.path == GUIDED, result.reason
        m = result.matches
        good = np.linalg.norm(m.mkpts0 - (m.mkpts1 / 2 + (320, 240)), axis=1) < 2.0
        assert good.mean() > 0.8, good.mean()
        correct[reuse_plain] = good.sum()
        reused = np.isin(m.kpts1.view(complex), plain.kpts1.view(complex)).all()
        assert reused == reuse_plain  # with reuse, every keypoint of image 1 is one of plain's
    assert correct[True] > 50 and correct[True] > 0.7 * correct[False], correct
