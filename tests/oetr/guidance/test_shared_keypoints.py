"""Keypoints detected once per image and level (:mod:`oetr.guidance.shared_keypoints`): which level serves a window,
which keypoints it matches and in which pixels, the budgets, the cache; and that ``oetr match``'s default
gives every image one keypoint per physical point across its pairs."""

from __future__ import annotations

import numpy as np
import pytest

from oetr.guidance.matching import Window, match_pair
from oetr.guidance.shared_keypoints import MAX_LEVEL, SharedKeypoints, base_ratio, level_factor, window_level
from oetr.matchers import FeatureMatcher, Features, make_matcher


class GridExtractor:
    """Keypoints at the centres of every 4th pixel (COLMAP convention), descriptors their level
    coordinates; records the budget and image size of every call."""

    def __init__(self, max_keypoints: int = 10_000, calls: list | None = None):
        self.max_keypoints, self.calls = max_keypoints, [] if calls is None else calls

    def with_budget(self, max_keypoints: int):
        return type(self)(max_keypoints, self.calls)

    def __call__(self, image: np.ndarray) -> Features:
        self.calls.append((self.max_keypoints, image.shape[1], image.shape[0]))
        ys, xs = np.mgrid[0 : image.shape[0] : 4, 0 : image.shape[1] : 4]
        xy = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64) + 0.5
        return Features(xy, xy.astype(np.float32), np.ones(len(xy), np.float32))


class FirstMatches:
    """Matches keypoint i with keypoint i; records what it was given."""

    def __init__(self):
        self.seen = []

    def __call__(self, f0: Features, f1: Features, size0, size1):
        self.seen.append((f0, f1, size0, size1))
        n = min(len(f0.keypoints), len(f1.keypoints))
        return np.stack([np.arange(n)] * 2, axis=1), np.ones(n)


def _shared(long_side=None, **kwargs) -> tuple[SharedKeypoints, GridExtractor, FirstMatches]:
    extractor, matcher = GridExtractor(), FirstMatches()
    return SharedKeypoints(FeatureMatcher(extractor, matcher), long_side, **kwargs), extractor, matcher


def test_levels_start_at_plain_resolution_and_step_by_root_two():
    assert base_ratio((2000, 1000), 1000) == 0.5 and base_ratio((640, 480), 1000) == 1.0  # never enlarged
    assert level_factor((2000, 1000), 1000, 2) == pytest.approx(1.0)
    size = (2000, 1000)
    plain = Window.whole(*size, 1000)
    assert window_level(plain, size, 1000) == 0
    crop = Window(100, 100, 400, 300, 400, 300)  # a crop at native size: twice plain's linear resolution
    assert window_level(crop, size, 1000) == 2
    assert window_level(Window(0, 0, 100, 100, 1000, 1000), size, 1000) == MAX_LEVEL  # 20x: capped
    assert window_level(Window(0, 0, 1000, 1000, 300, 300), size, 1000) == 0  # coarser than plain: level 0
    assert window_level(Window(0, 0, 100, 100, 140, 140), (640, 480), 1000) == 1  # a small image enlarged
    assert window_level(Window(0, 0, 100, 100, 400, 400), (640, 480), 1000) == 2  # at most 2x native


def test_each_image_is_detected_once_per_level_whatever_its_pairs():
    shared, extractor, _ = _shared()
    rng = np.random.default_rng(0)
    images = {name: rng.integers(0, 255, (60, 80, 3), np.uint8) for name in "abc"}
    whole = Window.whole(80, 60)
    found = {}
    for n0, n1 in [("a", "b"), ("a", "c"), ("b", "c")]:
        m = shared.pair(n0, n1).match_windows(images[n0], images[n1], (whole, whole))
        found.setdefault(n0, []).append(m.kpts0)
        found.setdefault(n1, []).append(m.kpts1)
    assert shared.detections == 3 and len(extractor.calls) == 3
    for name, sets in found.items():
        assert all(np.array_equal(sets[0], other) for other in sets[1:]), name  # the very same keypoints


def test_a_window_matches_its_levels_keypoints_inside_it_in_window_pixels():
    shared, extractor, matcher = _shared()
    image = np.zeros((60, 80, 3), np.uint8)
    window = Window(10, 20, 40, 30, 80, 60)  # zoom 2: level 2 (factor 2) of a 80x60 image
    m = shared.pair("a", "b").match_windows(image, image, (window, Window.whole(80, 60)))
    assert extractor.calls[0] == (16 * 10_000, 160, 120)  # level 2: 4x the pixels, DENSITY x 4 the budget
    f0, _, size0, _ = matcher.seen[0]
    assert size0 == (80, 60)
    level_xy = np.stack(np.meshgrid(np.arange(0, 160, 4), np.arange(0, 120, 4)), -1).reshape(-1, 2) + 0.5
    image_xy = level_xy / 2
    inside = (image_xy[:, 0] >= 10) & (image_xy[:, 0] < 50) & (image_xy[:, 1] >= 20) & (image_xy[:, 1] < 50)
    np.testing.assert_allclose(np.sort(f0.keypoints, axis=0), np.sort((image_xy[inside] - (10, 20)) * 2, axis=0))
    assert (f0.keypoints >= 0).all() and (f0.keypoints[:, 0] < 80).all() and (f0.keypoints[:, 1] < 60).all()
    np.testing.assert_allclose(np.sort(m.kpts0, axis=0), np.sort(image_xy[inside], axis=0))  # image pixels back
    np.testing.assert_array_equal(f0.descriptors, (f0.keypoints / 2 + (10, 20)) * 2)  # descriptors stay aligned


class ScoredExtractor(GridExtractor):
    """The grid keypoints with distinct scores (stronger to the right and down), at most the budget."""

    def __call__(self, image: np.ndarray) -> Features:
        f = super().__call__(image)
        scores = (f.keypoints[:, 0] + 1000 * f.keypoints[:, 1]).astype(np.float32)
        keep = np.sort(np.argsort(-scores)[: self.max_keypoints])
        return Features(f.keypoints[keep], f.descriptors[keep], scores[keep])


def test_a_window_gets_the_strongest_keypoints_a_crop_would_keep():
    matcher = FirstMatches()
    shared = SharedKeypoints(FeatureMatcher(ScoredExtractor(50), matcher), None)
    image = np.zeros((80, 80, 3), np.uint8)
    whole = Window.whole(80, 80)
    m = shared.pair("a", "b").match_windows(image, image, (whole, Window(0, 40, 40, 40, 40, 40)))
    f0, f1 = matcher.seen[0][:2]
    assert len(f0.keypoints) == 50 and len(f1.keypoints) == 50  # the budget in every window
    level = shared.level("a", image, 0)
    assert len(level.keypoints) == 4 * 50  # detected with DENSITY x the budget
    np.testing.assert_array_equal(np.sort(f0.scores), np.sort(level.scores)[-50:])  # whole: the 50 strongest
    inside = level.scores[(level.keypoints[:, 0] < 40) & (level.keypoints[:, 1] >= 40)]
    assert len(inside) > 50
    np.testing.assert_array_equal(np.sort(f1.scores), np.sort(inside)[-50:])  # the window: its 50 strongest
    assert len(m.kpts0) == len(f0.keypoints)


def test_evicted_levels_are_detected_again_identically():
    shared, _, _ = _shared(cache_bytes=1)  # room for one level only
    rng = np.random.default_rng(1)
    a, b = rng.integers(0, 255, (40, 40, 3), np.uint8), rng.integers(0, 255, (40, 40, 3), np.uint8)
    first = shared.level("a", a, 0)
    shared.level("b", b, 0)
    again = shared.level("a", a, 0)
    assert shared.detections == 3 and again is not first
    np.testing.assert_array_equal(first.keypoints, again.keypoints)


def test_shared_keypoints_match_a_zoomed_pair_as_well_as_crops():
    """A view and its 2x zoom on the left half (exact ground truth): guided by the boxes, the shared
    keypoints find about as many correct matches as the crops do, and far more than plain matching."""
    import cv2

    rng = np.random.default_rng(3)
    texture = cv2.GaussianBlur(rng.integers(0, 255, (480, 640), np.uint8), (0, 0), 1.5)
    image0 = cv2.cvtColor(cv2.normalize(texture, None, 0, 255, cv2.NORM_MINMAX), cv2.COLOR_GRAY2RGB)
    image1 = cv2.resize(image0[120:360, 160:480], (640, 480), interpolation=cv2.INTER_LINEAR)  # zoom 2
    box0, box1 = np.array([160.0, 120, 480, 360]), np.array([0.0, 0, 640, 480])
    sift = make_matcher("sift", max_keypoints=1024)
    shared = SharedKeypoints(sift, long_side=640)

    def correct(m) -> int:
        truth = (m.mkpts1 / 2) + (160, 120)
        return int((np.linalg.norm(m.mkpts0 - truth, axis=1) < 1.5).sum())

    plain = correct(match_pair(sift, image0, image1, long_side=640).matches)
    crops = correct(match_pair(sift, image0, image1, box0, box1, long_side=640).matches)
    result = match_pair(shared.pair("0", "1"), image0, image1, box0, box1, long_side=640)
    assert result.path == "guided"
    assert correct(result.matches) > 0.7 * crops and correct(result.matches) > 2 * plain, (plain, crops)
