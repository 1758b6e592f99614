"""What every matcher returns and is made of: :class:`Matches`, the :class:`Matcher` protocol, and
:class:`FeatureMatcher` (an extractor plus a descriptor matcher).

Images are RGB ``(H, W, 3)`` uint8 numpy arrays, matched as given (resizing and cropping are the
caller's business, see :mod:`oetr.guidance.matching`). Keypoints are ``(x, y)`` pixels in COLMAP's convention,
as everywhere in this package: ``(0, 0)`` is the top-left corner of the top-left pixel.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass
class Matches:
    """Keypoints of two images and the matches between them.

    Attributes:
        kpts0: ``(N, 2)`` float64 keypoints of image 0 (pixels, COLMAP convention).
        kpts1: ``(M, 2)`` float64 keypoints of image 1.
        matches: ``(K, 2)`` int64 index pairs ``(i into kpts0, j into kpts1)``.
        scores: ``(K,)`` float64 match confidence, higher is better (its scale depends on the matcher).
        descriptors0, descriptors1: ``(N, D)`` / ``(M, D)`` descriptors of the keypoints, as the extractor
            gives them (float32; uint8 for ORB), or ``None`` (a matcher without them, cached matches).
        keypoint_scores0, keypoint_scores1: ``(N,)`` / ``(M,)`` float32 detection scores (higher is
            stronger; comparable within one call only), or ``None``.
    """

    kpts0: np.ndarray
    kpts1: np.ndarray
    matches: np.ndarray
    scores: np.ndarray
    descriptors0: np.ndarray | None = None
    descriptors1: np.ndarray | None = None
    keypoint_scores0: np.ndarray | None = None
    keypoint_scores1: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.matches)

    @property
    def mkpts0(self) -> np.ndarray:
        """``(K, 2)`` matched keypoints of image 0."""
        return self.kpts0[self.matches[:, 0]]

    @property
    def mkpts1(self) -> np.ndarray:
        """``(K, 2)`` matched keypoints of image 1."""
        return self.kpts1[self.matches[:, 1]]


class Matcher(Protocol):
    """Anything that matches two RGB uint8 images."""

    def match(self, image0: np.ndarray, image1: np.ndarray) -> Matches: ...


@dataclass
class Features:
    """Keypoints ``(N, 2)`` float64 (COLMAP convention), descriptors ``(N, D)`` and ``(N,)`` float32
    detection scores (higher is stronger; ``None`` when the extractor has none) of one image."""

    keypoints: np.ndarray
    descriptors: np.ndarray
    scores: np.ndarray | None = None


class Extractor(Protocol):
    """Detects and describes the local features of one RGB uint8 image, at most ``max_keypoints``."""

    max_keypoints: int

    def __call__(self, image: np.ndarray) -> Features: ...

    def with_budget(self, max_keypoints: int) -> Extractor:
        """The same extractor with another keypoint budget."""
        ...


class DescriptorMatcher(Protocol):
    """Matches the features of two images."""

    def __call__(
        self, features0: Features, features1: Features, size0: tuple[int, int], size1: tuple[int, int]
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(K, 2)`` index pairs and ``(K,)`` scores; ``size`` is an image's ``(W, H)``."""
        ...


@dataclass
class FeatureMatcher:
    """A :class:`Matcher` made of an extractor and a descriptor matcher.

    Attributes:
        settings: what identifies its matches (name, keypoint budget, device, weights digests), as
            :func:`oetr.matchers.make_matcher` records it; ``None`` for a matcher assembled by hand.
            The match cache (:mod:`oetr.eval.cache`) keys on it.
    """

    extractor: Extractor
    matcher: DescriptorMatcher
    settings: dict | None = None

    def match(self, image0: np.ndarray, image1: np.ndarray) -> Matches:
        size0, size1 = (image0.shape[1], image0.shape[0]), (image1.shape[1], image1.shape[0])
        return self.match_features(self.extractor(image0), self.extractor(image1), size0, size1)

    def match_features(
        self, features0: Features, features1: Features, size0: tuple[int, int], size1: tuple[int, int]
    ) -> Matches:
        """Match two images' features, already extracted; ``size`` is an image's ``(W, H)`` in the pixels of
        its keypoints, which the result keeps (for the callers that map them back)."""
        if len(features0.keypoints) and len(features1.keypoints):
            matches, scores = self.matcher(features0, features1, size0, size1)
        else:
            matches, scores = np.zeros((0, 2), np.int64), np.zeros(0)
        return Matches(
            features0.keypoints,
            features1.keypoints,
            np.asarray(matches, np.int64).reshape(-1, 2),
            np.asarray(scores, np.float64),
            features0.descriptors,
            features1.descriptors,
            features0.scores,
            features1.scores,
        )
