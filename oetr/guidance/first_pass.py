"""The baseline users try first: overlap boxes from a cheap first matching pass.

Match the two images at a low resolution (SIFT by default, any matcher of :mod:`oetr.matchers`),
keep the RANSAC inliers of the two-view model that explains them (:mod:`oetr.geometry.two_view`: a fundamental
matrix, or a homography for planar scenes), and take each image's tight box around its inliers, in
original pixels. With fewer than ``min_inliers`` inliers the pass has found nothing to go by and the
whole images are the boxes (what a user would then match).

The tight box of the inliers is smaller than the true overlap whenever the matches do not reach its
borders (textureless margins, a zoomed-in image whose border regions match nothing), so it is a
baseline to beat, not an upper bound; ``oetr evaluate`` and the box report show it beside the whole
image, the ground truth and the model.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

from oetr.geometry.two_view import verified_inliers
from oetr.guidance.matching import Window
from oetr.matchers import MATCHERS, Matcher, make_matcher
from oetr.utils.settings_flags import GUIDANCE, setting


@dataclass
class MatchesOverlap:
    """Boxes from the RANSAC inliers of a low-resolution matching pass.

    Attributes:
        matcher: matcher name (:data:`oetr.matchers.MATCHERS`) of the first pass.
        long_side: the images are resized to this long side for it (pixels).
        threshold: MAGSAC++ inlier threshold, in pixels at that resolution.
        min_inliers: fewer inliers than this give the whole images.
        max_keypoints: keypoints per image of the first pass.
        planar_ratio: homography inliers / fundamental-matrix inliers above which the homography's are used.
    """

    matcher: str = setting("sift", "--overlap matches: matcher of the first pass", GUIDANCE, choices=list(MATCHERS))
    long_side: int = setting(320, "--overlap matches: long side of the first pass", GUIDANCE, type=int, metavar="PX")
    threshold: float = 2.0
    min_inliers: int = 8
    max_keypoints: int = 1024
    planar_ratio: float = 0.8
    _matcher: Matcher | None = field(default=None, init=False, repr=False)

    def settings(self) -> dict:
        """The settings above, as the report and the match cache record them."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.init}

    def load(self) -> MatchesOverlap:
        """Build the first pass's matcher now (else at the first pair), so that missing weights fail
        before any work; returns ``self``.

        Raises:
            FileNotFoundError: a learned matcher whose weights are not installed.
        """
        if self._matcher is None:
            self._matcher = make_matcher(self.matcher, max_keypoints=self.max_keypoints)
        return self

    def __call__(self, image0: np.ndarray, image1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(4,)`` float64 xyxy boxes (original pixels, COLMAP convention) of two RGB uint8 images."""
        self.load()
        windows = [Window.whole(im.shape[1], im.shape[0], self.long_side) for im in (image0, image1)]
        whole = [np.array([0.0, 0.0, im.shape[1], im.shape[0]]) for im in (image0, image1)]
        m = self._matcher.match(windows[0].apply(image0), windows[1].apply(image1))
        keep = verified_inliers(m.mkpts0, m.mkpts1, self.threshold, self.min_inliers, self.planar_ratio)
        if keep is None:
            return whole[0], whole[1]
        boxes = []
        for window, points, box in zip(windows, (m.mkpts0[keep], m.mkpts1[keep]), whole, strict=True):
            xy = window.to_image(points)
            boxes.append(np.clip(np.concatenate([xy.min(axis=0), xy.max(axis=0)]), 0, np.tile(box[2:], 2)))
        return boxes[0], boxes[1]
