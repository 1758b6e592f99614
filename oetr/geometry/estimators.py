"""Relative-pose estimators behind one protocol, on K-normalised points with a normalised threshold.

    estimator(x0, x1, threshold) -> (R, t, inliers) | None

``x0``, ``x1`` are ``(N, 2)`` matched points in normalised image coordinates (``K^-1 [u, v, 1]``, see
:func:`oetr.geometry.pinhole.to_normalized`); ``threshold`` is the inlier threshold in the same units (a pixel
threshold divided by the focal length, see :func:`normalized_threshold`). The result
maps camera 0 to camera 1 (``x1 = R x0 + s t`` for some ``s > 0``, ``t`` a unit vector), with the
``(N,)`` bool inliers; ``None`` with fewer than 5 matches or no solution.

Registered (:data:`ESTIMATORS`, :func:`make_estimator`):

* ``ransac``: OpenCV's RANSAC on the essential matrix, then cheirality (``recoverPose``): the field's
  protocol (SuperGlue, LoFTR, OETR). It stops as soon as its confidence is met, which on near-planar
  scenes can settle on a wrong motion that explains most matches. OpenCV seeds it on every call, so a
  pair's estimate does not depend on what ran before.
* ``magsac``: OpenCV's USAC MAGSAC++, more robust there and no slower.
* ``poselib``: PoseLib's LO-RANSAC with non-linear (Cauchy-loss) refinement of the inliers, what
  LightGlue and glue-factory report with. Run on the normalised points with identity cameras, so its
  threshold (``max_epipolar_error``, Sampson error) and its refinement's loss scale are in normalised
  units as well; its seed is fixed (PoseLib's default, 0). Given pixels and the real cameras instead,
  PoseLib divides the pixel threshold by ``2 / (1 / f0 + 1 / f1)`` rather than the mean focal length:
  for equal focal lengths the two give the same pose to the last bits (tested).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

from oetr.geometry.cameras import PairGeometry

PoseEstimate = tuple[np.ndarray, np.ndarray, np.ndarray]  # R (3, 3), unit t (3,), inliers (N,) bool
MIN_MATCHES = 5  # the minimal sample of the five-point solvers


class PoseEstimator(Protocol):
    """Relative pose from normalised matched points (see the module docstring)."""

    def __call__(self, x0: np.ndarray, x1: np.ndarray, threshold: float) -> PoseEstimate | None: ...


@dataclass(frozen=True)
class OpenCVEstimator:
    """``cv2.findEssentialMat`` with ``method`` (``cv2.RANSAC``, ``cv2.USAC_MAGSAC``) and ``confidence``.

    OpenCV may return several essential matrices; the one whose decomposition has the most points in
    front of both cameras wins (as in SuperGlue's ``estimate_pose``); the inliers are the RANSAC inliers
    in front of both cameras.
    """

    method: int = cv2.RANSAC
    confidence: float = 0.99999

    def __call__(self, x0: np.ndarray, x1: np.ndarray, threshold: float) -> PoseEstimate | None:
        if len(x0) < MIN_MATCHES:
            return None
        try:
            E, mask = cv2.findEssentialMat(
                x0, x1, np.eye(3), method=self.method, prob=self.confidence, threshold=threshold
            )
        except cv2.error:  # degenerate input (e.g. every match at one point) trips OpenCV's solver asserts
            return None
        if E is None or len(E) < 3:
            return None
        best = None
        for E_k in np.split(E, len(E) // 3):
            # distanceThresh must be a keyword: with OpenCV 5 a positional 1e9 selects another overload
            # that returns no inliers. 1e9 keeps distant points, which the default (50) would reject.
            n, R, t, inliers, _ = cv2.recoverPose(E_k, x0, x1, np.eye(3), distanceThresh=1e9, mask=mask.copy())
            if best is None or n > best[0]:
                best = (n, R, t[:, 0], inliers.ravel() > 0)
        if best[0] == 0:
            return None
        return best[1], best[2], best[3]


# A camera whose pixels are normalised coordinates: PoseLib then works in normalised units throughout.
_IDENTITY_CAMERA = {"model": "PINHOLE", "width": 2, "height": 2, "params": [1.0, 1.0, 0.0, 0.0]}


@dataclass(frozen=True)
class PoseLibEstimator:
    """``poselib.estimate_relative_pose`` (LO-RANSAC on the Sampson error, then bundle refinement).

    Attributes:
        max_iterations: RANSAC iterations at most (PoseLib's default).
        success_prob: RANSAC confidence (PoseLib's default).
    The refinement's Cauchy loss scale is half the threshold, what PoseLib's Python wrapper sets when
    given none (checked: the same pose either way).
    """

    max_iterations: int = 100_000
    success_prob: float = 0.9999

    def __call__(self, x0: np.ndarray, x1: np.ndarray, threshold: float) -> PoseEstimate | None:
        import poselib

        if len(x0) < MIN_MATCHES:
            return None
        ransac = {
            "max_epipolar_error": threshold,
            "max_iterations": self.max_iterations,
            "success_prob": self.success_prob,
        }
        bundle = {"loss_scale": 0.5 * threshold}
        pose, info = poselib.estimate_relative_pose(
            np.ascontiguousarray(x0, np.float64),
            np.ascontiguousarray(x1, np.float64),
            _IDENTITY_CAMERA,
            _IDENTITY_CAMERA,
            ransac,
            bundle,
        )
        inliers = np.asarray(info["inliers"], bool)
        norm = np.linalg.norm(pose.t)
        if inliers.sum() < MIN_MATCHES or not norm > 0:
            return None
        return np.asarray(pose.R), np.asarray(pose.t) / norm, inliers


ESTIMATORS: dict[str, Callable[[], PoseEstimator]] = {
    "ransac": lambda: OpenCVEstimator(cv2.RANSAC),
    "magsac": lambda: OpenCVEstimator(cv2.USAC_MAGSAC),
    "poselib": PoseLibEstimator,
}


def make_estimator(name: str) -> PoseEstimator:
    """The estimator registered as ``name`` (:data:`ESTIMATORS`), with its default settings."""
    if name not in ESTIMATORS:
        raise ValueError(f"unknown pose estimator {name!r}; choose one of {', '.join(ESTIMATORS)}")
    return ESTIMATORS[name]()


def normalized_threshold(
    threshold: float, geometry: PairGeometry, scale0: Sequence[float], scale1: Sequence[float]
) -> float:
    """An inlier threshold in pixels at the matching resolution -> normalised units.

    The field's protocol divides a pixel threshold by the mean focal length of the two cameras
    (:attr:`oetr.geometry.cameras.PairGeometry.mean_focal_length`); at the matching resolution those are the
    resized cameras, whose focal lengths are ``sx fx`` and ``sy fy``. Every overlap mode of :mod:`oetr.eval.runner`
    uses the plain resize of each image here, so that the modes differ in their matches only.

    Args:
        threshold: pixels of the images as the matcher saw them whole (e.g. 1 px at 640 px).
        geometry: the cameras of the original images.
        scale0, scale1: ``(sx, sy)`` resized / original pixels of each image
            (:attr:`oetr.guidance.matching.Window.scale`).
    """
    resized = PairGeometry(geometry.camera0.scaled(*scale0), geometry.camera1.scaled(*scale1), geometry.T_0to1)
    return float(threshold / resized.mean_focal_length)
