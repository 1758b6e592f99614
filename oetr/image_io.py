"""Decoding images from bytes, the one way every reader of the toolkit does it."""

from __future__ import annotations

# cv2 before anything that may import pycolmap (see oetr.cli).
import cv2
import numpy as np


def decode_image(data: bytes | np.ndarray | None) -> np.ndarray | None:
    """Encoded image bytes -> ``(H, W, 3)`` uint8 RGB, ``None`` when absent or not decodable.

    EXIF orientation is ignored: intrinsics and boxes refer to the stored pixel grid.
    """
    if data is None:
        return None
    buffer = np.frombuffer(data, np.uint8) if isinstance(data, bytes) else data
    image = cv2.imdecode(buffer, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION) if buffer.size else None
    return None if image is None else np.ascontiguousarray(image[..., ::-1])
