"""Guided matching whose keypoints chain into tracks: every image's keypoints are detected once per
resolution level and shared by all of its pairs; the overlap boxes choose *which* of them are matched,
and at which level.

Per-pair crops (:func:`oetr.guidance.matching.match_windows` with a plain :class:`~oetr.matchers.Matcher`) detect
keypoints in each pair's own crop, so one physical point gets a slightly different keypoint in every
pair, or none: on weakly textured images such keypoints do not chain into the tracks structure from
motion needs. :class:`SharedKeypoints` keeps the guidance and drops the per-pair detection:

* **Levels.** Level ``k`` of an image is the whole image resized by ``f_k = s * LEVEL_STEP ** k``
  for ``k = 0 .. MAX_LEVEL``, where ``s`` (:func:`base_ratio`) is plain matching's ratio of an image
  longer than ``long_side``, and 1 for a smaller one (never enlarged, as ``oetr match`` matches a pair
  of smaller images at their size; a pair that enlarges it is served by a higher level).
  Its keypoints are detected on demand, with a budget of ``max_keypoints * min(DENSITY * (f_k / s) **
  2, MAX_BUDGET)``: the level's area times :data:`DENSITY`, so that a window covering ``1 / DENSITY``
  of its level can still get the ``max_keypoints`` a crop would. Detections are cached per image and
  level (least recently used dropped beyond ``cache_bytes``; detection is deterministic, so a
  recomputed level gives the same keypoints).
* **Which level.** A guided window (:func:`oetr.guidance.matching.plan_windows`) resizes its crop by ``r``
  (:attr:`~oetr.guidance.matching.Window.scale`, averaged over both axes); it is served by the level nearest to
  ``r`` on a log scale, never below level 0 (plain's resolution) nor above :data:`MAX_LEVEL` or
  :data:`MAX_UPSAMPLE` times the native resolution (enlarging further shows no more detail).
* **Which keypoints.** Those of that level whose image coordinates lie inside the window
  (``x0 <= x < x0 + width``, the same for ``y``), the ``max_keypoints`` strongest of them (by detection
  score, when the extractor gives scores), as a crop detected with that budget would keep; passed to
  the descriptor matcher in the window's pixels at the level's resolution, with the window's size at
  that resolution as the image size (as a crop would have been matched). A whole-image window of level
  0 thus gets the keypoints plain detection finds (the strongest ``max_keypoints`` of the same
  candidates).

Every pair's keypoints are then exactly the image's cached keypoints (the same float coordinates), so
:class:`oetr.hloc.keypoint_pool.FeaturePool` merges them across pairs at distance 0 and each physical
point keeps one keypoint in all of the image's pairs. Pixels are COLMAP's (``(0, 0)`` the top-left
corner of the image), as everywhere in this package.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, replace

import numpy as np

from oetr.guidance.matching import Window, resize_ratio
from oetr.matchers import FeatureMatcher, Features, Matches

LEVEL_STEP = math.sqrt(2)  # the finest zoom steps that still halve the number of levels of a ladder of 2
MAX_LEVEL = 4  # levels up to 4x plain's linear resolution (16x its keypoints), where crops rarely go
MAX_UPSAMPLE = 2.0  # no level enlarges the image more than this
DENSITY = 4  # a window down to a quarter of its level's area gets a crop's keypoints
MAX_BUDGET = 16  # times max_keypoints: a level's budget is capped (detection time, the cache's memory)
CACHE_BYTES = 2 * 1024**3  # detections kept in memory (~2 MB per image and level of 4096 SIFT keypoints)


@dataclass(frozen=True)
class LevelFeatures:
    """One image's keypoints at one level.

    Attributes:
        keypoints: ``(N, 2)`` float64 in the *original* image's pixels.
        descriptors: ``(N, D)`` as the extractor gives them; scores: ``(N,)`` float32 or ``None``.
        factor: the level's resize factor, level pixels per original pixel.
    """

    keypoints: np.ndarray
    descriptors: np.ndarray
    scores: np.ndarray | None
    factor: float

    @property
    def nbytes(self) -> int:
        scores = 0 if self.scores is None else self.scores.nbytes
        return self.keypoints.nbytes + self.descriptors.nbytes + scores


def base_ratio(size: tuple[int, int], long_side: int | None) -> float:
    """``s``: level 0's resize factor of an image of ``(W, H)`` pixels, at most 1."""
    return min(1.0, resize_ratio(*size, long_side))


def level_factor(size: tuple[int, int], long_side: int | None, level: int) -> float:
    """``f_k``: level ``level``'s resize factor of an image of ``(W, H)`` pixels."""
    return base_ratio(size, long_side) * LEVEL_STEP**level


def window_level(window: Window, size: tuple[int, int], long_side: int | None) -> int:
    """The level that serves ``window`` of an image of ``(W, H)`` pixels (module docstring)."""
    base = base_ratio(size, long_side)
    top = min(MAX_LEVEL, math.floor(math.log(MAX_UPSAMPLE / base) / math.log(LEVEL_STEP) + 1e-9))
    return min(top, max(0, round(math.log(float(np.mean(window.scale)) / base) / math.log(LEVEL_STEP))))


class SharedKeypoints:
    """Detect each image's keypoints once per level and match pairs' windows on them.

    Args:
        matcher: an extractor plus a descriptor matcher; the extractor's budget is its
            ``max_keypoints`` and :meth:`with_budget` gives one of another budget.
        long_side: plain matching's long side (``None``: native size), level 0's resolution.
        cache_bytes: detections kept in memory, least recently used dropped first.
    """

    def __init__(self, matcher: FeatureMatcher, long_side: int | None, cache_bytes: int = CACHE_BYTES):
        self.matcher, self.long_side, self.cache_bytes = matcher, long_side, cache_bytes
        self._cache: OrderedDict[tuple[str, int], LevelFeatures] = OrderedDict()
        self._cached_bytes = 0
        self._extractors: dict[int, object] = {}
        self.detections = 0  # levels detected (recomputations included)

    def _extractor(self, level: int):
        if level not in self._extractors:
            base = self.matcher.extractor
            self._extractors[level] = base.with_budget(base.max_keypoints * min(DENSITY * 2**level, MAX_BUDGET))
        return self._extractors[level]

    def level(self, name: str, image: np.ndarray, level: int) -> LevelFeatures:
        """Image ``name``'s (RGB uint8 ``(H, W, 3)``) keypoints at ``level``, from the cache when there."""
        key = (name, level)
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        size = (image.shape[1], image.shape[0])
        window = Window(0, 0, *size, *size).rescaled(level_factor(size, self.long_side, level))
        found: Features = self._extractor(level)(window.apply(image))
        features = LevelFeatures(window.to_image(found.keypoints), found.descriptors, found.scores, window.scale.mean())
        self.detections += 1
        self._cache[key] = features
        self._cached_bytes += features.nbytes
        while len(self._cache) > 1 and self._cached_bytes > self.cache_bytes:
            self._cached_bytes -= self._cache.popitem(last=False)[1].nbytes
        return features

    def select(self, name: str, image: np.ndarray, window: Window) -> tuple[Features, np.ndarray, tuple[int, int]]:
        """The keypoints of ``window``'s level inside it, in window pixels at that level; their image
        coordinates; and the window's ``(W, H)`` at that level."""
        size = (image.shape[1], image.shape[0])
        features = self.level(name, image, window_level(window, size, self.long_side))
        xy = features.keypoints
        at_level = window.rescaled(features.factor)
        index = np.flatnonzero(window.holds(xy))
        budget = self.matcher.extractor.max_keypoints
        if features.scores is not None and len(index) > budget:  # the strongest, in detection order
            index = np.sort(index[np.argsort(-features.scores[index], kind="stable")[:budget]])
        scores = None if features.scores is None else features.scores[index]
        selected = Features(at_level.from_image(xy[index]), features.descriptors[index], scores)
        return selected, xy[index], (at_level.out_width, at_level.out_height)

    def pair(self, name0: str, name1: str) -> PairOfImages:
        """What :func:`oetr.guidance.matching.match_pair` and :func:`oetr.guidance.check.checked_match` take as the
        matcher of the pair of images ``name0`` and ``name1``."""
        return PairOfImages(self, name0, name1)


@dataclass(frozen=True)
class PairOfImages:
    """The shared keypoints of one pair of named images, matched window by window
    (:class:`oetr.guidance.matching.WindowMatcher`)."""

    shared: SharedKeypoints
    name0: str
    name1: str

    def match_windows(self, image0: np.ndarray, image1: np.ndarray, windows: tuple[Window, Window]) -> Matches:
        """Match the keypoints of each image's level inside its window; keypoints in image pixels."""
        f0, xy0, size0 = self.shared.select(self.name0, image0, windows[0])
        f1, xy1, size1 = self.shared.select(self.name1, image1, windows[1])
        return replace(self.shared.matcher.match_features(f0, f1, size0, size1), kpts0=xy0, kpts1=xy1)
