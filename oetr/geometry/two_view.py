"""Which matches of two images are geometrically consistent: the RANSAC inliers of the right model.

The model is chosen as COLMAP's two-view geometry does: a fundamental matrix (MAGSAC++, OpenCV),
unless a homography explains at least ``planar_ratio`` of its inliers. That is a planar scene or a
rotating camera, where the fundamental matrix is degenerate and lets outliers through along
arbitrary epipolar lines; the homography's inliers are the verified ones then.
"""

from __future__ import annotations

import cv2
import numpy as np


def verified_inliers(
    points0: np.ndarray, points1: np.ndarray, threshold: float = 2.0, min_inliers: int = 8, planar_ratio: float = 0.8
) -> np.ndarray | None:
    """``(K,)`` bool inlier mask of ``(K, 2)`` matched points (pixels), ``None`` when fewer than
    ``min_inliers`` (at least 8) matches are verified.

    Args:
        threshold: MAGSAC++ inlier threshold in pixels.
        planar_ratio: homography inliers / fundamental-matrix inliers above which the homography's are used.
    """
    if len(points0) < max(min_inliers, 8):
        return None
    points0, points1 = np.asarray(points0, np.float64), np.asarray(points1, np.float64)
    masks = []
    for fit in (cv2.findFundamentalMat, cv2.findHomography):
        try:
            _, mask = fit(points0, points1, cv2.USAC_MAGSAC, threshold, confidence=0.999, maxIters=10000)
        except cv2.error:  # degenerate point sets (e.g. all on a line)
            mask = None
        masks.append(np.zeros(len(points0), bool) if mask is None else mask.ravel().astype(bool))
    fundamental, homography = masks
    keep = homography if homography.sum() >= planar_ratio * fundamental.sum() else fundamental
    return keep if keep.sum() >= max(min_inliers, 8) else None
