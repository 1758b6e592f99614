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


def relative_pose(cam0_from_world: np.ndarray, cam1_from_world: np.ndarray) -> np.ndarray:
    """``(4, 4)`` ``T_0to1`` mapping camera-0 coordinates to camera-1 coordinates."""
    return cam1_from_world @ np.linalg.inv(cam0_from_world)
