"""Drawing helpers shared by every picture the toolkit writes (predictions, shards, reports, training panels)."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np


def fit_height(image: np.ndarray, height: int) -> tuple[np.ndarray, float]:
    """``image`` resized to ``height`` rows (aspect kept, area interpolation) and the scale applied."""
    s = height / image.shape[0]
    resized = cv2.resize(image, (max(1, round(image.shape[1] * s)), height), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(resized), s


def draw_box(
    canvas: np.ndarray,
    box: Sequence[float],
    colour: tuple[int, int, int],
    scale: float = 1.0,
    offset: tuple[int, int] = (0, 0),
    thickness: int = 2,
) -> None:
    """Draw the xyxy ``box`` (image pixels, corner convention) on ``canvas`` in place.

    The box is scaled by ``scale`` and shifted by ``offset`` (``(dx, dy)`` canvas pixels, for images
    pasted side by side). A box ``[x0, x1)`` covers the pixels ``x0 .. x1 - 1``, so the rectangle's far
    corner is ``x1 - 1``, never left of ``x0`` (a box under a pixel wide stays visible). Coordinates
    are clamped to a range OpenCV accepts, so a huge or absurd box cannot overflow the drawing.
    """
    limit = 1 << 20
    scaled = np.clip(np.nan_to_num(np.asarray(box, np.float64) * scale, posinf=limit, neginf=-limit), -limit, limit)
    x0, y0, x1, y1 = (round(float(v)) for v in scaled)
    dx, dy = offset
    cv2.rectangle(canvas, (x0 + dx, y0 + dy), (max(x0, x1 - 1) + dx, max(y0, y1 - 1) + dy), colour, thickness)
