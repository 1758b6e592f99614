"""Similarity alignment of a reconstruction's frame to a ground-truth frame, from camera centres.

An SfM model is known up to a similarity (scale, rotation, translation): before its poses can be compared
with ground truth, its world frame is mapped onto the ground truth's by the least-squares similarity of
the camera centres (Umeyama 1991, the closed form that extends Horn's method with the reflection case).
It is written here rather than taken from pycolmap: ``pycolmap.estimate_sim3d`` (4.2) gives ``None`` when
either point set lies on a plane through the origin (checked: centres at height 0 of a ground-truth frame,
or any planar set moved there), though the similarity is determined then.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oetr.geometry.cameras import Pose

MIN_CENTERS = 3  # a similarity needs three non-collinear centres: two leave a rotation about their baseline
# Relative size of the second singular value of the cross-covariance below which the points count as collinear.
COLLINEAR = 1e-9


@dataclass(frozen=True, eq=False)
class Similarity:
    """``x_tgt = scale * R @ x_src + t``: maps points of the source (model) frame to the target (ground-truth) frame.

    Attributes:
        scale: ``> 0``, target units per source unit.
        R: ``(3, 3)`` rotation.
        t: ``(3,)`` translation, target units.
    """

    scale: float
    R: np.ndarray
    t: np.ndarray

    def apply(self, points: np.ndarray) -> np.ndarray:
        """``(..., 3)`` source points -> ``(..., 3)`` target points."""
        return self.scale * np.asarray(points, np.float64) @ self.R.T + self.t

    def align_pose(self, cam_from_src: Pose) -> Pose:
        """A camera's world-to-camera pose in the source frame -> the same camera's world-to-camera pose in
        the target frame, its camera coordinates in target units.

        ``x_cam = R_c x_src + t_c`` and ``x_src = R^T (x_tgt - t) / scale`` give, scaled by ``scale``,
        ``x_cam' = (R_c R^T) x_tgt + (scale t_c - R_c R^T t)``; its centre is ``apply(centre)``.
        """
        R = cam_from_src.R @ self.R.T
        return Pose.from_rt(R, self.scale * cam_from_src.t - R @ self.t)


def align_centers(src: np.ndarray, tgt: np.ndarray) -> Similarity | None:
    """The least-squares similarity mapping ``src`` onto ``tgt``: argmin over ``(s, R, t)`` of
    ``sum_i |tgt_i - (s R src_i + t)|^2`` with ``det R = +1``.

    Umeyama's closed form: with centred points ``X = src - mean(src)``, ``Y = tgt - mean(tgt)``, the
    cross-covariance ``Y^T X = U D V^T`` and ``S = diag(1, 1, det(U) det(V))``, ``R = U S V^T``,
    ``s = trace(D S) / sum |X_i|^2`` and ``t = mean(tgt) - s R mean(src)``. It is unique when the
    cross-covariance has rank 2 or more: planar points are fine, collinear ones are not.

    Args:
        src, tgt: ``(N, 3)`` corresponding points (camera centres of the model and of the ground truth).
    Returns:
        The similarity, or ``None`` when it is not determined: fewer than :data:`MIN_CENTERS` points, or
        points that are (nearly) coincident or collinear.
    """
    src, tgt = np.asarray(src, np.float64), np.asarray(tgt, np.float64)
    if src.shape != tgt.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"expected two (N, 3) arrays of corresponding points, got {src.shape} and {tgt.shape}")
    if len(src) < MIN_CENTERS:
        return None
    src_mean, tgt_mean = src.mean(axis=0), tgt.mean(axis=0)
    X, Y = src - src_mean, tgt - tgt_mean
    U, D, Vt = np.linalg.svd(Y.T @ X)
    if D[1] <= COLLINEAR * D[0]:  # also true of coincident points (D = 0)
        return None
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U) * np.linalg.det(Vt))])
    R = U @ S @ Vt
    scale = float(np.trace(np.diag(D) @ S) / np.sum(X**2))
    return Similarity(scale, R, tgt_mean - scale * R @ src_mean)
