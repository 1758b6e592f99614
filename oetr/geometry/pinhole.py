"""Pinhole camera geometry in numpy.

Conventions: pixel coordinates have ``(0, 0)`` at the top-left corner of the top-left pixel (the
centre of pixel ``(col u, row v)`` is ``(u + 0.5, v + 0.5)``, as in COLMAP); ``K`` is ``(3, 3)``;
poses are ``(4, 4)`` ``cam_from_world`` matrices (``x_cam = R x_world + t``); depth is z-depth.
"""

from __future__ import annotations

import numpy as np


def pixel_centers(width: int, height: int, stride: int = 1) -> np.ndarray:
    """``(H', W', 2)`` centres ``(x, y)`` of every ``stride``-th pixel (``H' = ceil(H / stride)``)."""
    xs = np.arange(0, width, stride) + 0.5
    ys = np.arange(0, height, stride) + 0.5
    return np.stack(np.meshgrid(xs, ys), axis=-1)


def unproject(xy: np.ndarray, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels with z-depth -> camera coordinates.

    Args:
        xy: ``(..., 2)`` pixel coordinates; depth: ``(...)`` z-depth; K: ``(3, 3)``.
    Returns:
        ``(..., 3)`` points in the camera frame.
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    skew = K[0, 1]
    y = (xy[..., 1] - cy) / fy
    x = (xy[..., 0] - cx - skew * y) / fx
    return np.stack([x * depth, y * depth, depth], axis=-1)


def transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a ``(4, 4)`` rigid transform to ``(..., 3)`` points."""
    return points @ T[:3, :3].T + T[:3, 3]


def project(points_cam: np.ndarray, K: np.ndarray, eps: float = 1e-12) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points -> pixels.

    Returns:
        xy: ``(..., 2)`` pixel coordinates (meaningless where not in front);
        z: ``(...)`` depth of each point (``> 0`` means in front of the camera).
    """
    z = points_cam[..., 2]
    safe = np.where(np.abs(z) < eps, eps, z)
    xy = (points_cam @ K.T)[..., :2] / safe[..., None]
    return xy, z


# --- Epipolar geometry and pose errors ---------------------------------------------------------


def to_normalized(xy: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels -> normalised image coordinates: ``(x, y)`` of ``K^-1 [u, v, 1]^T`` (the camera ray at z = 1).

    Args:
        xy: ``(..., 2)`` pixel coordinates; K: ``(3, 3)``.
    Returns:
        ``(..., 2)`` dimensionless coordinates.
    """
    return unproject(xy, np.ones(xy.shape[:-1]), K)[..., :2]


def skew(v: np.ndarray) -> np.ndarray:
    """``(3, 3)`` matrix ``[v]_x`` with ``[v]_x @ w = v x w``."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def essential_from_pose(T_0to1: np.ndarray) -> np.ndarray:
    """``(3, 3)`` essential matrix ``E = [t]_x R`` of ``T_0to1``, so that ``x1^T E x0 = 0``.

    ``x0``, ``x1`` are homogeneous normalised coordinates of one point in cameras 0 and 1.
    """
    return skew(T_0to1[:3, 3]) @ T_0to1[:3, :3]


def symmetric_epipolar_distance(x0: np.ndarray, x1: np.ndarray, E: np.ndarray) -> np.ndarray:
    """Squared symmetric epipolar distance of correspondences, in normalised coordinates.

    ``d = (x1^T E x0)^2 * (1 / ((E x0)_1^2 + (E x0)_2^2) + 1 / ((E^T x1)_1^2 + (E^T x1)_2^2))``: the sum of
    the squared distances of each point to the epipolar line of the other. (The official OETR code
    forgets the squares in the denominators, which makes its "distance" depend on the scale of E.)

    Args:
        x0, x1: ``(N, 2)`` normalised coordinates (see :func:`to_normalized`); E: ``(3, 3)``.
    Returns:
        ``(N,)`` squared distances (units: normalised coordinates squared).
    """
    x0h = np.concatenate([x0, np.ones_like(x0[:, :1])], axis=1)
    x1h = np.concatenate([x1, np.ones_like(x1[:, :1])], axis=1)
    line1 = x0h @ E.T  # epipolar lines of x0 in image 1
    line0 = x1h @ E  # epipolar lines of x1 in image 0
    algebraic = np.sum(x1h * line1, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):  # a degenerate E has no lines: inf / nan
        return algebraic**2 * (
            1.0 / (line1[:, 0] ** 2 + line1[:, 1] ** 2) + 1.0 / (line0[:, 0] ** 2 + line0[:, 1] ** 2)
        )


def rotation_error(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Angle in degrees of the rotation ``R_est^T R_gt`` (0 to 180)."""
    cos = (np.trace(R_est.T @ R_gt) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def translation_error(t_est: np.ndarray, t_gt: np.ndarray, min_norm: float = 1e-12) -> float:
    """Angle in degrees between translation directions, sign ambiguity folded: ``min(e, 180 - e)`` (0 to 90).

    An essential matrix fixes the translation up to scale *and sign*, hence the fold. A ground truth
    without translation (pure rotation) has no direction; its error is 0, as in SuperGlue's evaluation.
    """
    n_gt, n_est = np.linalg.norm(t_gt), np.linalg.norm(t_est)
    if n_gt < min_norm:
        return 0.0
    cos = np.dot(t_est, t_gt) / max(n_est * n_gt, min_norm)
    angle = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    return min(angle, 180.0 - angle)


def pose_error(T_0to1: np.ndarray, R: np.ndarray | None, t: np.ndarray | None) -> tuple[float, float, float]:
    """Rotation, translation and pose error in degrees of an estimate against the ground truth ``T_0to1``.

    The pose error is ``max(rotation error, translation error)``. A failed estimate (``R`` is ``None``)
    has all three errors ``inf``.
    """
    if R is None or t is None:
        return np.inf, np.inf, np.inf
    err_R = rotation_error(R, T_0to1[:3, :3])
    err_t = translation_error(t, T_0to1[:3, 3])
    return err_R, err_t, max(err_R, err_t)
