"""Pose estimates cached per (matched points, cameras, estimators, thresholds), so that a re-run whose matches
all come from the match cache (:mod:`oetr.eval.cache`) does not run RANSAC again either: on a shard build,
recomputing the poses was 86 % of a cached re-run.

An entry (``<cache>/poses/<pair key>-<digest>.npz``, :class:`~oetr.eval.entries.EntryFolder`) holds, for every
estimator and inlier threshold of the sweep, what :func:`oetr.eval.metrics.estimate_errors` needs: the rotation,
the unit translation and the number of inliers, or that there was no estimate. Its identity
(:func:`pose_identity`) is everything an estimate depends on: a digest of the matched pixels themselves
(not of the match entry, whose matches may be recomputed), both intrinsic matrices (the points are
normalised with them), each estimator's settings (its ``repr``) with the version of the library behind it,
and the normalised thresholds. The errors against the true pose are recomputed on every run (cheap, and
the true pose is not part of the key). Entries are untrusted on reading (:func:`check_estimates`): one whose
arrays are not what :meth:`PoseCache.store` writes, or whose estimates are not poses (an R that is no rotation,
a t that is no unit vector), is unusable, logged, counted and estimated again.
"""

from __future__ import annotations

import functools
import hashlib
from collections.abc import Mapping, Sequence
from importlib import metadata
from pathlib import Path

import cv2
import numpy as np

from oetr.eval.entries import EntryFolder, InvalidEntryError, check_finite, checked_array
from oetr.eval.metrics import PoseErrors, counted, estimate_errors, normalized_points
from oetr.geometry.cameras import PairGeometry
from oetr.geometry.estimators import PoseEstimator
from oetr.matchers import Matches

# One estimate: R (3, 3), unit t (3,) and the inlier count, or None where the estimator found no pose.
CountedEstimate = tuple[np.ndarray, np.ndarray, int] | None
# How far a cached estimate's R may be from a rotation (R^T R = I, det R = +1) and its t from unit length: the
# estimators' own are within 1e-12; a forged R (a reflection, a scaled matrix) would pass off its errors as real.
POSE_TOLERANCE = 1e-4


def points_digest(mkpts0: np.ndarray, mkpts1: np.ndarray) -> str:
    """A short digest of matched pixels ``(K, 2)`` of both images (as float64, with their shapes)."""
    h = hashlib.sha256()
    for points in (mkpts0, mkpts1):
        points = np.ascontiguousarray(points, np.float64)
        h.update(str(points.shape).encode())
        h.update(points.data)
    return h.hexdigest()[:24]


@functools.cache
def _library(estimator_type: type) -> str:
    """The library and version behind an estimator (its results may change with either)."""
    if estimator_type.__name__.startswith("PoseLib"):
        return f"poselib {metadata.version('poselib')}"
    return f"opencv {cv2.__version__}"


def pose_identity(
    pair_key: str,
    mkpts0: np.ndarray,
    mkpts1: np.ndarray,
    geometry: PairGeometry,
    estimators: Mapping[str, PoseEstimator],
    thresholds: Sequence[float],
) -> dict:
    """The JSON-able identity of a pose entry (module docstring); ``thresholds`` are normalised
    (:func:`oetr.geometry.estimators.normalized_threshold`)."""
    return {
        "pair": pair_key,
        "points": points_digest(mkpts0, mkpts1),
        "cameras": [geometry.camera0.K.tolist(), geometry.camera1.K.tolist()],
        # A list of pairs, not a dict: the entry's rows follow this order, and the digest's sorted keys would lose it.
        "estimators": [[name, f"{e!r} ({_library(type(e))})"] for name, e in estimators.items()],
        "thresholds": [float(t) for t in thresholds],
    }


class PoseCache(EntryFolder):
    """Pose entries in ``folder``; :meth:`load` and :meth:`store` take ``{(estimator, threshold index): estimate}``."""

    what = "pose cache entry"

    def load(self, identity: dict, num_matches: int) -> dict[tuple[str, int], CountedEstimate] | None:
        """The estimates of ``identity`` (made from ``num_matches`` matches); ``None`` when absent, unusable
        (logged and counted) or when overwriting."""
        names, count = _estimator_names(identity), len(identity["thresholds"])

        def parse(arrays: dict[str, np.ndarray]) -> dict[tuple[str, int], CountedEstimate]:
            check_estimates(arrays, len(names), count, num_matches)
            return {
                (name, j): (arrays["R"][i, j], arrays["t"][i, j], int(arrays["inliers"][i, j]))
                if arrays["found"][i, j]
                else None
                for i, name in enumerate(names)
                for j in range(count)
            }

        return self.load_entry(self._path(identity), identity, parse)

    def store(self, identity: dict, estimates: Mapping[tuple[str, int], CountedEstimate]) -> None:
        """Write the estimates of ``identity`` (:meth:`~oetr.eval.entries.EntryFolder.store_entry`)."""
        names, count = _estimator_names(identity), len(identity["thresholds"])
        shape = (len(names), count)
        arrays = {"R": np.zeros((*shape, 3, 3)), "t": np.zeros((*shape, 3)), "inliers": np.zeros(shape, np.int64)}
        arrays["found"] = np.zeros(shape, bool)
        for i, name in enumerate(names):
            for j in range(count):
                estimate = estimates[name, j]
                if estimate is not None:
                    arrays["R"][i, j], arrays["t"][i, j], arrays["inliers"][i, j] = estimate
                    arrays["found"][i, j] = True
        self.store_entry(self._path(identity), identity, arrays)

    def _path(self, identity: dict) -> Path:
        return self.entry_path(identity["pair"], identity)


def _estimator_names(identity: dict) -> list[str]:
    """The estimators of ``identity`` in the order of the entry's rows."""
    return [name for name, _ in identity["estimators"]]


def check_estimates(arrays: dict[str, np.ndarray], estimators: int, thresholds: int, num_matches: int) -> None:
    """Raise :class:`~oetr.eval.entries.InvalidEntryError` unless ``arrays`` are what :meth:`PoseCache.store`
    writes for that many estimators and thresholds (dtypes and shapes checked before any value): ``R``
    ``(E, T, 3, 3)`` and ``t`` ``(E, T, 3)`` finite float64, ``inliers`` ``(E, T)`` int64 in ``[0, num_matches]``,
    ``found`` ``(E, T)`` bool; every estimate found a rotation and a unit translation (up to
    :data:`POSE_TOLERANCE`), every other one no inliers."""
    shape = (estimators, thresholds)
    R = checked_array(arrays, "R", np.float64, (*shape, 3, 3))
    t = checked_array(arrays, "t", np.float64, (*shape, 3))
    inliers = checked_array(arrays, "inliers", np.int64, shape)
    found = checked_array(arrays, "found", np.bool_, shape)
    check_finite("R", R)
    check_finite("t", t)
    if inliers.size and (inliers.min() < 0 or inliers.max() > num_matches):
        raise InvalidEntryError(f"inliers: outside [0, {num_matches}]")
    if (inliers[~found] != 0).any():
        raise InvalidEntryError("inliers: estimates that found no pose have some")
    _check_poses(R[found], t[found])


def _check_poses(R: np.ndarray, t: np.ndarray) -> None:
    """Raise :class:`~oetr.eval.entries.InvalidEntryError` unless every ``(n, 3, 3)`` ``R`` is a rotation and
    every ``(n, 3)`` ``t`` has unit length (up to :data:`POSE_TOLERANCE`)."""
    with np.errstate(over="ignore", invalid="ignore"):  # forged huge values: inf and NaN fail the comparisons
        error = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max(initial=0)
        det = np.linalg.det(R)
        norm = np.linalg.norm(t, axis=-1)
    if not error <= POSE_TOLERANCE or not (np.abs(det - 1) <= POSE_TOLERANCE).all():
        raise InvalidEntryError("R: not a rotation (R^T R = I, det R = +1)")
    if not (np.abs(norm - 1) <= POSE_TOLERANCE).all():
        raise InvalidEntryError("t: not a unit translation")


def pose_errors(
    pair_key: str,
    geometry: PairGeometry,
    matches: Matches,
    estimators: Mapping[str, PoseEstimator],
    thresholds: Mapping[float, float],
    cache: PoseCache | None,
) -> dict[str, dict[float, PoseErrors]]:
    """``{estimator: {threshold px: errors}}`` of a pair's matches against its true pose, every estimate made at
    its normalised threshold (``thresholds``: px -> normalised) or, all of the pair's at once, read from ``cache``."""
    identity = estimates = None
    if cache is not None:
        identity = pose_identity(pair_key, matches.mkpts0, matches.mkpts1, geometry, estimators, thresholds.values())
        estimates = cache.load(identity, len(matches.matches))
    if estimates is None:
        x0, x1 = normalized_points(matches.mkpts0, matches.mkpts1, geometry)
        estimates = {
            (name, j): counted(estimator(x0, x1, normalized))
            for name, estimator in estimators.items()
            for j, normalized in enumerate(thresholds.values())
        }
        if cache is not None:
            cache.store(identity, estimates)
    return {
        name: {t: estimate_errors(estimates[name, j], geometry) for j, t in enumerate(thresholds)}
        for name in estimators
    }
