"""Exact overlap boxes of two views related by a homography (planar scenes, rotating cameras).

``H`` maps pixels of image 0 to pixels of image 1 in COLMAP's convention (``(0, 0)`` is the
top-left corner of the top-left pixel, so a pixel's centre is ``(u + 0.5, v + 0.5)``); the files of
the Oxford/HPatches benchmarks use OpenCV's convention (integer centres), which
:func:`from_centre_convention` converts. Box of image 0 = the tight box of the pixels of image 0
whose centre maps in front of camera 1 (positive homogeneous scale, with the sign of ``H`` chosen so
that image 0's centre is in front) and inside image 1; box 1 the same with ``H^-1``. ``None`` when
nothing is covisible. The sign rule assumes that the plane point under image 0's centre lies in front of
camera 1 (true of the pairs made here; under an extreme tilt it may not be, and the sign must come from
the cameras instead).
"""

from __future__ import annotations

import numpy as np

from oetr.geometry.pinhole import pixel_centers


def from_centre_convention(H: np.ndarray) -> np.ndarray:
    """A homography between integer-centred pixel coordinates (OpenCV) -> the same in corner coordinates."""
    shift = np.array([[1.0, 0, 0.5], [0, 1, 0.5], [0, 0, 1]])
    return shift @ H @ np.linalg.inv(shift)


def to_centre_convention(H: np.ndarray) -> np.ndarray:
    """The inverse of :func:`from_centre_convention` (e.g. for ``cv2.warpPerspective``)."""
    shift = np.array([[1.0, 0, 0.5], [0, 1, 0.5], [0, 0, 1]])
    return np.linalg.inv(shift) @ H @ shift


def covisible_mask(H: np.ndarray, size0: tuple[int, int], size1: tuple[int, int]) -> np.ndarray:
    """``(H0, W0)`` bool: pixels of image 0 (``size0 = (W0, H0)``) whose centres ``H`` maps inside image 1."""
    w0, h0 = size0
    H = np.asarray(H, np.float64)
    # H and -H are the same homography: fix the sign so that the image centre maps in front (w > 0).
    H = H * np.sign(H[2] @ [w0 / 2, h0 / 2, 1.0] or 1.0)
    xy = pixel_centers(w0, h0).reshape(-1, 2)
    p = np.concatenate([xy, np.ones((len(xy), 1))], axis=1) @ H.T
    with np.errstate(divide="ignore", invalid="ignore"):
        q = p[:, :2] / p[:, 2:3]
    w1, h1 = size1
    inside = (p[:, 2] > 0) & (q[:, 0] >= 0) & (q[:, 0] <= w1) & (q[:, 1] >= 0) & (q[:, 1] <= h1)
    return inside.reshape(h0, w0)


def mask_box(mask: np.ndarray) -> np.ndarray | None:
    """``(4,)`` xyxy tight box of the True pixels of a ``(H, W)`` mask (whole pixels), ``None`` if none."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if not len(rows):
        return None
    return np.array([cols[0], rows[0], cols[-1] + 1, rows[-1] + 1], np.float64)


def homography_boxes(
    H: np.ndarray, size0: tuple[int, int], size1: tuple[int, int]
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The ground-truth overlap boxes of two images related by ``H`` (image 0 -> image 1, corner convention)."""
    return (
        mask_box(covisible_mask(H, size0, size1)),
        mask_box(covisible_mask(np.linalg.inv(H), size1, size0)),
    )
