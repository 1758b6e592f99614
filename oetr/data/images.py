"""Decoding images from bytes, the one way every reader of the toolkit does it, and the pixel limit.

An image's size is read from its header (Pillow, nothing decoded) before OpenCV decodes it: a PNG of
30000x30000 pixels in one colour is under 3 MB on disk and 2.7 GB decoded (5.5 GB at the peak of
``oetr predict``). Images above :data:`MAX_PIXELS` are refused; callers may raise the limit.
"""

from __future__ import annotations

import io

# cv2 before anything that may import pycolmap (see oetr.cli.main).
import cv2
import numpy as np
from PIL import Image

# Pixels (width x height) of the largest image decoded by default: 100 megapixels, 300 MB as RGB uint8.
# Pillow's own decompression-bomb limit plays the same role for Pillow; this one is the toolkit's.
MAX_PIXELS = 100_000_000


def header_size(data: bytes | np.ndarray) -> tuple[int, int] | None:
    """``(W, H)`` of encoded image bytes from their header (nothing is decoded), ``None`` when Pillow
    does not recognise the bytes as an image.

    The format plug-ins are called as ``PIL.Image.open`` calls them, without its decompression-bomb
    check: that check raises on large images instead of giving their size, whatever limit the caller has.
    """
    Image.init()
    buffer = io.BytesIO(data)
    prefix = buffer.read(16)
    for name in Image.ID:
        factory, accept = Image.OPEN[name]
        try:
            result = True if accept is None else accept(prefix)
            if result and not isinstance(result, str):  # a string is a warning of a near miss
                buffer.seek(0)
                return factory(buffer, "").size
        except Exception:  # plug-ins raise many kinds on bytes that are not their format
            continue
    return None


def check_pixels(size: tuple[int, int], max_pixels: int = MAX_PIXELS) -> None:
    """Raise ValueError when a ``(W, H)`` image has more than ``max_pixels`` pixels."""
    w, h = size
    if w * h > max_pixels:
        raise ValueError(f"{w}x{h} image: {w * h:,} pixels, above the limit of {max_pixels:,}")


def decode_image(data: bytes | np.ndarray | None, *, max_pixels: int = MAX_PIXELS) -> np.ndarray | None:
    """Encoded image bytes -> ``(H, W, 3)`` uint8 RGB, ``None`` when absent, not decodable, of a format
    whose size Pillow cannot read from its header (Radiance HDR, PFM), or above ``max_pixels`` pixels.

    EXIF orientation is ignored: intrinsics and boxes refer to the stored pixel grid.
    """
    if data is None:
        return None
    buffer = np.frombuffer(data, np.uint8) if isinstance(data, bytes) else data
    size = header_size(buffer) if buffer.size else None
    if size is None or size[0] * size[1] > max_pixels:
        return None
    image = cv2.imdecode(buffer, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    return None if image is None else np.ascontiguousarray(image[..., ::-1])
