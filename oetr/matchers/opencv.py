"""Classical features (OpenCV): SIFT and ORB.

SIFT detects as many keypoints as COLMAP's and describes them as COLMAP does, so that a keypoint budget is what
limits it and its matches are COLMAP's. OpenCV's default contrast threshold (0.04) keeps about half of what COLMAP's
SIFT keeps; 0.015 keeps as many (OpenCV's count over COLMAP's, 8 images each of 12 real photo collections of
``../shared/data/photo_collections``, no budget: median 1.00, range 0.91-1.35; 0.02, the nominal equivalent of
COLMAP's peak threshold 0.02 / 3, gives 0.85-0.90). The descriptors are RootSIFT (L1-normalised, square-rooted:
COLMAP's ``L1_ROOT``; Euclidean distances between them are Hellinger distances between the SIFT histograms).

OpenCV puts pixel centres at integers, so its keypoints get ``+ 0.5`` here to be COLMAP coordinates
(checked: a symmetric blob centred on ``(u + 0.5, v + 0.5)`` is found by SIFT at ``pt = (u, v)``; SIFT
runs with ``enable_precise_upscale``, without which its keypoints are biased by about a quarter pixel).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from oetr.matchers.base import Features


@dataclass
class SIFT:
    """OpenCV SIFT: the ``max_keypoints`` strongest keypoints (by DoG response) and their 128-D descriptors.

    Attributes:
        max_keypoints: at most this many keypoints are kept, the strongest.
        contrast_threshold: OpenCV's DoG contrast threshold (OpenCV's default 0.04; 0.015 detects as many as
            COLMAP, see the module docstring).
        root: RootSIFT descriptors (unit L1 norm, then the square root: unit L2 norm), as COLMAP's; ``False``:
            OpenCV's (L2-normalised, times 512).
    """

    max_keypoints: int = 4096
    contrast_threshold: float = 0.015
    root: bool = True

    def __post_init__(self):
        self._sift = cv2.SIFT_create(
            nfeatures=self.max_keypoints, contrastThreshold=self.contrast_threshold, enable_precise_upscale=True
        )

    def with_budget(self, max_keypoints: int) -> SIFT:
        """The same detector keeping at most ``max_keypoints`` keypoints."""
        return replace(self, max_keypoints=max_keypoints)

    def __call__(self, image: np.ndarray) -> Features:
        keypoints, descriptors = self._sift.detectAndCompute(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), None)
        if not keypoints:
            return Features(np.zeros((0, 2)), np.zeros((0, 128), np.float32), np.zeros(0, np.float32))
        if len(keypoints) > self.max_keypoints:  # OpenCV keeps every keypoint tied with the last one it keeps
            order = np.argsort([-k.response for k in keypoints], kind="stable")[: self.max_keypoints]
            keypoints, descriptors = [keypoints[i] for i in order], descriptors[order]
        xy = np.array([k.pt for k in keypoints], np.float64) + 0.5
        if self.root:
            descriptors = np.sqrt(descriptors / np.maximum(descriptors.sum(axis=1, keepdims=True), 1e-12))
        return Features(xy, descriptors.astype(np.float32), np.array([k.response for k in keypoints], np.float32))


@dataclass
class ORB:
    """OpenCV ORB keypoints and 256-bit binary descriptors (``(N, 32)`` uint8)."""

    max_keypoints: int = 4096
    scale_factor: float = 1.2

    def __post_init__(self):
        self._orb = cv2.ORB_create(nfeatures=self.max_keypoints, scaleFactor=self.scale_factor)

    def with_budget(self, max_keypoints: int) -> ORB:
        """The same detector keeping at most ``max_keypoints`` keypoints."""
        return replace(self, max_keypoints=max_keypoints)

    def __call__(self, image: np.ndarray) -> Features:
        keypoints, descriptors = self._orb.detectAndCompute(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), None)
        if not keypoints:
            return Features(np.zeros((0, 2)), np.zeros((0, 32), np.uint8), np.zeros(0, np.float32))
        # ORB detects on a pyramid and reports level coordinates times the level scale; the centre of
        # a level pixel sits at (pt / s + 0.5) * s in the full image.
        xy = np.array([k.pt for k in keypoints], np.float64)
        level_scale = self.scale_factor ** np.array([k.octave for k in keypoints], np.float64)
        scores = np.array([k.response for k in keypoints], np.float32)
        return Features(xy + 0.5 * level_scale[:, None], descriptors, scores)
