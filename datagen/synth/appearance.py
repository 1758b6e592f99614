"""Strong appearance changes of a rendered view: night, a thermal-like sensor, low texture.

Geometry is untouched (depth, poses and boxes stay exact); only the pixels change, as between a
day and a night photo or an RGB and a single-channel sensor: the cases where correspondence
evidence fails and a box must come from what is left. Strengths are drawn per view, so that no
single setting is learnt.
"""

from __future__ import annotations

import cv2
import numpy as np

APPEARANCES = ("same", "night", "thermal", "low-texture")
CHANGED = APPEARANCES[1:]


def changed_appearance(image: np.ndarray, kind: str, rng: np.random.Generator) -> np.ndarray:
    """``image`` (``(H, W, 3)`` RGB uint8) as another time or sensor would see it.

    * ``night``: dark (gain 0.25-0.5 after a gamma of 1.8-2.4) with sensor noise (sigma 0.01-0.05);
    * ``thermal``: one grey channel, inverted or not, blurred (sigma 1-3 px): a single-channel sensor
      whose contrast is unrelated to the visible one's;
    * ``low-texture``: blurred (sigma 2-4 px) with 0.3-0.6 of the contrast;
    * ``same``: unchanged.

    Returns an ``(H, W, 3)`` uint8 image (the thermal one with three equal channels).
    """
    if kind not in APPEARANCES:
        raise ValueError(f"appearance must be one of {', '.join(APPEARANCES)}, got {kind!r}")
    x = image.astype(np.float32) / 255
    if kind == "night":
        noise = rng.normal(0, rng.uniform(0.01, 0.05), x.shape).astype(np.float32)
        x = x ** rng.uniform(1.8, 2.4) * rng.uniform(0.25, 0.5) + noise
    elif kind == "thermal":
        grey = cv2.cvtColor(x, cv2.COLOR_RGB2GRAY)
        if rng.random() < 0.7:
            grey = 1 - grey
        grey = cv2.GaussianBlur(grey, (0, 0), rng.uniform(1.0, 3.0))
        x = np.repeat(grey[..., None], 3, axis=2)
    elif kind == "low-texture":
        contrast = rng.uniform(0.3, 0.6)
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(2.0, 4.0)) * contrast + (1 - contrast) / 2
    return (np.clip(x, 0, 1) * 255 + 0.5).astype(np.uint8)
