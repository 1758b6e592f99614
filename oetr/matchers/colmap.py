"""COLMAP's own SIFT (pycolmap's CPU feature extractor): the features ``pycolmap.extract_features`` stores.

For structure from motion where the reference is COLMAP's own pipeline: on real photo collections its
keypoints chain into longer tracks than OpenCV's at the same count (exhaustive pairs of ``kermit``: 683 points,
mean track length 4.45 with these, 626 and 4.17 with :class:`oetr.matchers.opencv.SIFT`; pycolmap's own pipeline
660 and 4.49), at about 8x OpenCV's CPU time (0.4-0.8 s for a 1024 x 768 photo on 2 cores).

Keypoints are COLMAP's, which are the toolkit's pixels already (``(0, 0)`` the top-left corner of the image).
Descriptors are COLMAP's RootSIFT (``L1_ROOT``), stored by COLMAP as bytes (the unit vector times 512) and made
unit float32 vectors here. COLMAP keeps the ``max_num_features`` detections of largest scale; the keypoint score is
that scale, so that windows choosing their strongest keypoints keep what COLMAP would.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from oetr.matchers.base import Features


@dataclass
class ColmapSIFT:
    """pycolmap's SIFT on the CPU with COLMAP's default options; ``max_keypoints`` is its ``max_num_features``: the
    keypoints are those ``pycolmap.extract_features`` stores with that option (tested), about that many places,
    some with two orientations (so more keypoints than the budget: 7200 a 1024 x 768 photo at 8192, 13800 at most
    on the photo collections)."""

    max_keypoints: int = 8192

    def __post_init__(self):
        from oetr.utils.colmap import pycolmap

        options = pycolmap.FeatureExtractionOptions()
        options.sift.max_num_features = self.max_keypoints
        options.use_gpu = False
        before, pycolmap.logging.minloglevel = pycolmap.logging.minloglevel, 1  # not its INFO line per extractor
        try:
            self._extractor = pycolmap.FeatureExtractor.create(options)
        finally:
            pycolmap.logging.minloglevel = before

    def with_budget(self, max_keypoints: int) -> ColmapSIFT:
        """The same extractor keeping at most ``max_keypoints`` places."""
        return replace(self, max_keypoints=max_keypoints)

    def __call__(self, image: np.ndarray) -> Features:
        keypoints, descriptors = self._extractor.extract_from_uint8_array(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY))
        if not len(keypoints):
            return Features(np.zeros((0, 2)), np.zeros((0, 128), np.float32), np.zeros(0, np.float32))
        xy = np.array([(k.x, k.y) for k in keypoints], np.float64)
        scale = np.array([k.compute_scale() for k in keypoints], np.float32)
        d = np.asarray(descriptors.data, np.float32)
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
        return Features(xy, d, scale)
