"""Matching and relative-pose metrics as the field defines them (SuperGlue, LoFTR, IMC 2021, OETR).

Per pair (:func:`evaluate_pair` -> :class:`PairResult`):

* **pose error**: ``max(rotation error, translation error)`` in degrees of the pose recovered from
  the matches by a pose estimator of :mod:`oetr.geometry.estimators` (OpenCV's RANSAC on K-normalised points
  by default, :func:`pose_errors`); the translation error folds the sign ambiguity,
  ``min(e, 180 - e)``; a pair whose pose cannot be estimated has error ``inf``.
* **correct match**: squared symmetric epipolar distance (normalised coordinates, ground-truth
  essential matrix) below ``5e-4``, see :func:`oetr.geometry.pinhole.symmetric_epipolar_distance`.
* **precision**: correct matches / matches (0 for a pair without matches).
* **matching score**: correct matches / keypoints detected in image 0 (0 without keypoints). With
  guided matching the keypoints are those detected in the crop, as in the paper.

Over pairs (:func:`aggregate`): pose AUC at 5/10/20 degrees (:func:`pose_auc`), IMC mAA@10
(:func:`mean_average_accuracy`), and the means of the per-pair precision and matching score, overall
and per overlap-scale-ratio stratum of the paper's Table 2 (:data:`oetr.geometry.boxes.SCALE_STRATUM_NAMES`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from oetr.geometry.boxes import SCALE_STRATUM_NAMES, scale_stratum
from oetr.geometry.cameras import PairGeometry
from oetr.geometry.estimators import OpenCVEstimator, PoseEstimate, PoseEstimator
from oetr.geometry.pinhole import essential_from_pose, pose_error, symmetric_epipolar_distance, to_normalized

AUC_THRESHOLDS = (5.0, 10.0, 20.0)  # degrees
EPIPOLAR_THRESHOLD = 5e-4  # squared symmetric epipolar distance, normalised coordinates
RANSAC_THRESHOLD = 1.0  # pixels (divided by the mean focal length: see oetr.geometry.estimators)


def pose_auc(errors: Sequence[float], thresholds: Sequence[float] = AUC_THRESHOLDS) -> list[float]:
    """Area under the cumulative pose-error curve up to each threshold, divided by the threshold.

    The curve is the recall ``r(e)`` = share of pairs with error <= e, drawn through the points
    ``(0, 0), (e_1, 1/n), (e_2, 2/n), ...`` of the sorted errors and joined by straight lines
    (trapezoids), flat from the last error below the threshold up to the threshold; ``inf`` errors
    (failures) never enter the curve but count in ``n``. In ``[0, 1]``; an empty list gives 0.
    This is SuperGlue's ``pose_auc``.
    """
    errors = np.sort(np.asarray(errors, np.float64))
    if errors.size == 0:
        return [0.0 for _ in thresholds]
    recall = np.arange(1, errors.size + 1) / errors.size
    errors, recall = np.r_[0.0, errors], np.r_[0.0, recall]
    aucs = []
    for t in thresholds:
        below = int(np.searchsorted(errors, t, side="left"))  # points with error < t
        e = np.r_[errors[:below], t]
        r = np.r_[recall[:below], recall[below - 1]]
        aucs.append(float(np.sum((e[1:] - e[:-1]) * (r[1:] + r[:-1]) / 2) / t))
    return aucs


def mean_average_accuracy(errors: Sequence[float], max_threshold: int = 10) -> float:
    """IMC 2021 mAA: the mean over thresholds ``1, 2, ..., max_threshold`` degrees of the share of
    pairs with error ``< threshold``. In ``[0, 1]``; failures (``inf``) are never accurate."""
    errors = np.asarray(errors, np.float64)
    if errors.size == 0:
        return 0.0
    thresholds = np.arange(1, max_threshold + 1, dtype=np.float64)
    return float(np.mean(errors[None, :] < thresholds[:, None]))


def normalized_points(mkpts0: np.ndarray, mkpts1: np.ndarray, geometry: PairGeometry) -> tuple[np.ndarray, np.ndarray]:
    """Matched pixels ``(N, 2)`` of the pair's two images -> ``(N, 2)`` normalised coordinates of each."""
    x0 = to_normalized(np.asarray(mkpts0, np.float64), geometry.camera0.K)
    x1 = to_normalized(np.asarray(mkpts1, np.float64), geometry.camera1.K)
    return x0, x1


def epipolar_errors(kpts0: np.ndarray, kpts1: np.ndarray, geometry: PairGeometry) -> np.ndarray:
    """``(N,)`` squared symmetric epipolar distances of matched pixels ``(N, 2)`` under the true pose."""
    if len(kpts0) == 0:
        return np.zeros(0)
    x0, x1 = normalized_points(kpts0, kpts1, geometry)
    return symmetric_epipolar_distance(x0, x1, essential_from_pose(geometry.T_0to1.matrix))


@dataclass
class PairResult:
    """Metrics of one image pair.

    Attributes:
        key: pair identifier.
        error_R, error_t, error_pose: rotation, translation and pose error in degrees (``inf`` on failure).
        num_keypoints0, num_keypoints1: keypoints detected in each image (in the crops when guided).
        num_matches, num_correct, num_inliers: matches, epipolar-correct matches, RANSAC inliers.
        precision, matching_score: see the module docstring.
        scale_ratio: ground-truth overlap scale ratio (paper Eq. 5) for the strata, or ``None``.
        path: how the pair was matched (e.g. ``"plain"``, ``"guided"``, ``"fallback-..."``), or ``None``.
    """

    key: str
    error_R: float
    error_t: float
    error_pose: float
    num_keypoints0: int
    num_keypoints1: int
    num_matches: int
    num_correct: int
    num_inliers: int
    precision: float
    matching_score: float
    scale_ratio: float | None = None
    path: str | None = None

    def to_dict(self) -> dict:
        """A plain dict; failures keep their ``inf`` errors (``json.dumps`` writes ``Infinity``)."""
        return asdict(self)


@dataclass(frozen=True)
class PoseErrors:
    """The pose a pose estimator recovered from a pair's matches, against the true pose.

    Attributes:
        error_R, error_t, error_pose: rotation, translation and pose error in degrees (``inf`` on failure).
        num_inliers: the estimator's inliers (0 on failure).
    """

    error_R: float
    error_t: float
    error_pose: float
    num_inliers: int


def pose_errors(
    mkpts0: np.ndarray, mkpts1: np.ndarray, geometry: PairGeometry, estimator: PoseEstimator, threshold: float
) -> PoseErrors:
    """Estimate the pose of matched pixels ``(K, 2)`` with ``estimator`` at the *normalised* inlier
    ``threshold`` (:func:`oetr.geometry.estimators.normalized_threshold`) and measure it against the true pose."""
    return estimate_errors(counted(estimator(*normalized_points(mkpts0, mkpts1, geometry), threshold)), geometry)


def counted(estimate: PoseEstimate | None) -> tuple[np.ndarray, np.ndarray, int] | None:
    """An estimator's ``(R, t, inliers)`` with the ``(N,)`` inlier mask as its count (``None`` stays)."""
    return None if estimate is None else (estimate[0], estimate[1], int(estimate[2].sum()))


def estimate_errors(estimate: tuple[np.ndarray, np.ndarray, int] | None, geometry: PairGeometry) -> PoseErrors:
    """The errors of an estimate ``(R (3, 3), unit t (3,), inlier count)`` (``None``: none found) against the
    pair's true pose."""
    R, t, inliers = estimate if estimate is not None else (None, None, 0)
    return PoseErrors(*pose_error(geometry.T_0to1.matrix, R, t), inliers)


def pair_result(
    mkpts0: np.ndarray,
    mkpts1: np.ndarray,
    geometry: PairGeometry,
    num_keypoints0: int,
    num_keypoints1: int,
    pose: PoseErrors,
    *,
    key: str = "",
    scale_ratio: float | None = None,
    path: str | None = None,
    epipolar_threshold: float = EPIPOLAR_THRESHOLD,
) -> PairResult:
    """The :class:`PairResult` of matched pixels ``(K, 2)`` whose pose was measured as ``pose``."""
    correct = epipolar_errors(mkpts0, mkpts1, geometry) < epipolar_threshold
    num_correct = int(correct.sum())
    return PairResult(
        key=key,
        error_R=pose.error_R,
        error_t=pose.error_t,
        error_pose=pose.error_pose,
        num_keypoints0=int(num_keypoints0),
        num_keypoints1=int(num_keypoints1),
        num_matches=len(correct),
        num_correct=num_correct,
        num_inliers=pose.num_inliers,
        precision=num_correct / len(correct) if len(correct) else 0.0,
        matching_score=num_correct / num_keypoints0 if num_keypoints0 else 0.0,
        scale_ratio=scale_ratio,
        path=path,
    )


def evaluate_pair(
    mkpts0: np.ndarray,
    mkpts1: np.ndarray,
    geometry: PairGeometry,
    num_keypoints0: int,
    num_keypoints1: int,
    *,
    key: str = "",
    scale_ratio: float | None = None,
    path: str | None = None,
    threshold: float | None = None,
    estimator: PoseEstimator | None = None,
    epipolar_threshold: float = EPIPOLAR_THRESHOLD,
) -> PairResult:
    """Every per-pair metric of matched pixels ``mkpts0``/``mkpts1`` ``(K, 2)`` against the true pose.

    Args:
        geometry: the cameras of the images the keypoints are in, and their true relative pose.
        num_keypoints0, num_keypoints1: keypoints detected in each image (the matching-score denominator).
        threshold: the estimator's inlier threshold in normalised units; by default
            :data:`RANSAC_THRESHOLD` pixels of the keypoints' images over the pair's mean focal length
            (when the keypoints were matched at another resolution, see
            :func:`oetr.geometry.estimators.normalized_threshold`).
        estimator: a pose estimator of :mod:`oetr.geometry.estimators` (OpenCV's RANSAC by default).
        epipolar_threshold: squared normalised distance of a correct match.
    """
    if threshold is None:
        threshold = RANSAC_THRESHOLD / geometry.mean_focal_length
    pose = pose_errors(mkpts0, mkpts1, geometry, estimator or OpenCVEstimator(), threshold)
    return pair_result(
        mkpts0,
        mkpts1,
        geometry,
        num_keypoints0,
        num_keypoints1,
        pose,
        key=key,
        scale_ratio=scale_ratio,
        path=path,
        epipolar_threshold=epipolar_threshold,
    )


def summarize(results: Sequence[PairResult], thresholds: Sequence[float] = AUC_THRESHOLDS) -> dict:
    """The metrics of a set of pairs: ``{"pairs", "auc@5", "auc@10", "auc@20", "maa@10", "precision",
    "matching_score", "num_matches", "failures", "paths"}``; AUC, mAA, precision and matching score in
    ``[0, 1]``, precision, matching score and match count averaged over pairs."""
    errors = [r.error_pose for r in results]
    summary: dict = {"pairs": len(results)}
    for t, auc in zip(thresholds, pose_auc(errors, thresholds), strict=True):
        summary[f"auc@{t:g}"] = auc
    summary["maa@10"] = mean_average_accuracy(errors)
    summary["precision"] = float(np.mean([r.precision for r in results])) if results else 0.0
    summary["matching_score"] = float(np.mean([r.matching_score for r in results])) if results else 0.0
    summary["num_matches"] = float(np.mean([r.num_matches for r in results])) if results else 0.0
    summary["failures"] = sum(not math.isfinite(e) for e in errors)
    paths: dict[str, int] = {}
    for r in results:
        if r.path is not None:
            paths[r.path] = paths.get(r.path, 0) + 1
    summary["paths"] = paths
    return summary


def aggregate(results: Sequence[PairResult], thresholds: Sequence[float] = AUC_THRESHOLDS) -> dict:
    """:func:`summarize` over all pairs, plus ``"strata"``: the same per scale-ratio stratum of the
    paper's Table 2 (``"[1,2)"`` ... ``"[4,inf)"``, every stratum listed, empty ones with 0 pairs),
    for the pairs that have a ``scale_ratio``."""
    summary = summarize(results, thresholds)
    strata: dict[str, list[PairResult]] = {name: [] for name in SCALE_STRATUM_NAMES}
    for r in results:
        if r.scale_ratio is not None:
            strata[scale_stratum(r.scale_ratio)].append(r)
    summary["strata"] = {name: summarize(rs, thresholds) for name, rs in strata.items()}
    return summary
