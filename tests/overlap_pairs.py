"""Image pairs with exact overlap boxes: two crops of one procedural texture, each resized.

The crops are integer rectangles of the texture; a crop ``[x0, x1) x [y0, y1)`` resized to
``w x h`` maps a texture coordinate ``x`` to ``(x - x0) * w / (x1 - x0)`` (pixel corners, as cv2's
resize does). The overlap box of each image is the crops' intersection mapped that way.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class OverlapPair:
    image0: np.ndarray  # (H0, W0, 3) uint8 RGB
    image1: np.ndarray
    box0: np.ndarray  # (4,) float32 xyxy in image0 pixels
    box1: np.ndarray


def texture(size: int, rng: np.random.Generator) -> np.ndarray:
    """``(size, size, 3)`` uint8 RGB: colour noise summed over octaves (structure at every scale)."""
    image = np.zeros((size, size, 3), np.float32)
    for cells, weight in ((4, 1.0), (8, 0.8), (16, 0.6), (32, 0.5), (64, 0.3)):
        noise = rng.random((cells, cells, 3), dtype=np.float32)
        image += weight * cv2.resize(noise, (size, size), interpolation=cv2.INTER_CUBIC)
    image = (image - image.min()) / (image.max() - image.min())
    return (image * 255).astype(np.uint8)


def overlap_pair(base: np.ndarray, size0, size1, rng: np.random.Generator, min_overlap: int = 30) -> OverlapPair:
    """Two overlapping crops of ``base``, resized to ``size0`` and ``size1`` = ``(W, H)``."""
    height, width = base.shape[:2]
    while True:
        crops = []
        for out_w, out_h in (size0, size1):
            scale = rng.uniform(1.0, min(2.2, width / out_w, height / out_h))  # texture px per output px
            cw, ch = int(out_w * scale), int(out_h * scale)
            if crops:  # the second crop near the first
                ax0, ay0, ax1, ay1 = crops[0]
                cx = (ax0 + ax1) / 2 + rng.uniform(-0.4, 0.4) * (ax1 - ax0)
                cy = (ay0 + ay1) / 2 + rng.uniform(-0.4, 0.4) * (ay1 - ay0)
                x, y = int(np.clip(cx - cw / 2, 0, width - cw)), int(np.clip(cy - ch / 2, 0, height - ch))
            else:
                x, y = int(rng.integers(0, width - cw)), int(rng.integers(0, height - ch))
            crops.append((x, y, x + cw, y + ch))
        a, b = crops
        inter = (max(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), min(a[3], b[3]))
        if inter[2] - inter[0] > min_overlap and inter[3] - inter[1] > min_overlap:
            break
    images, boxes = [], []
    for (x0, y0, x1, y1), (out_w, out_h) in zip(crops, (size0, size1), strict=True):
        images.append(cv2.resize(base[y0:y1, x0:x1], (out_w, out_h), interpolation=cv2.INTER_AREA))
        sx, sy = out_w / (x1 - x0), out_h / (y1 - y0)
        box = [(inter[0] - x0) * sx, (inter[1] - y0) * sy, (inter[2] - x0) * sx, (inter[3] - y0) * sy]
        boxes.append(np.array(box, np.float32))
    return OverlapPair(images[0], images[1], boxes[0], boxes[1])
