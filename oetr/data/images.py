"""Reading and decoding images, the one way every reader of the toolkit does it, and the pixel limit.

An image's size is read from its header (Pillow, nothing decoded) before OpenCV decodes it: a PNG of
30000x30000 pixels in one colour is under 3 MB on disk and 2.7 GB decoded (5.5 GB at the peak of
``oetr predict``). Images above :data:`MAX_PIXELS` are refused; callers may raise the limit.

Image *files* (``oetr predict``, ``match``, ``reconstruct``, ``evaluate --pairs``) are read through
:func:`image_file_size` and :func:`read_image_file`, which raise :class:`ImageFileError` with one wording per
failure: ``<path>: no such image file``, ``<path>: cannot read the image (<system's reason>)``,
``<path>: not a decodable image`` (no header Pillow reads, damaged data, or data that decode to another size
than the header's) and ``<path>: <W>x<H> image: <n> pixels, above the limit of <max> (--max-pixels raises it)``.
Encoded bytes already in memory (shard samples) are decoded by :func:`decode_image`.

Every size that a user or a file can set has an upper bound, checked before anything of that size is allocated,
and input beyond it is refused in one line naming the file (or flag) and the problem (the command line exits
with status 2). The bounds that several commands share are here: :data:`MAX_PIXELS` (images),
:data:`DECODER_MAX_PIXELS` (the most a pixel limit may be raised to) and :data:`MAX_LONG_SIDE` (the side images
are resized to for the network).
"""

from __future__ import annotations

import io
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

# Pixels (width x height) of the largest image decoded by default: 100 megapixels, 300 MB as RGB uint8.
# Pillow's own decompression-bomb limit plays the same role for Pillow; this one is the toolkit's.
MAX_PIXELS = 100_000_000
# OpenCV's CV_IO_MAX_IMAGE_PIXELS: its decoders raise on larger images, so no pixel limit may exceed it.
DECODER_MAX_PIXELS = 1 << 30
# px: the longest side an image is resized to for the network, as a checkpoint's config may ask for
# (oetr.model.config.INT_LIMITS["long_side"]): about 4x the paper's 1200 px.
MAX_LONG_SIDE = 8192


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


class ImageFileError(ValueError):
    """An image file that cannot be used: ``"<path>: <problem>"`` in the module docstring's wordings."""

    def __init__(self, path: str | Path, problem: str):
        super().__init__(f"{path}: {problem}")
        self.path, self.problem = Path(path), problem


def image_file_bytes(path: str | Path) -> np.ndarray:
    """The encoded bytes of an image file, ``(N,)`` uint8."""
    path = Path(path)
    if not path.is_file():
        raise ImageFileError(path, "no such image file")
    try:
        return np.fromfile(path, np.uint8)
    except OSError as e:
        raise ImageFileError(path, f"cannot read the image ({e.strerror or e})") from e


def checked_size(path: str | Path, data: np.ndarray, max_pixels: int = MAX_PIXELS) -> tuple[int, int]:
    """``(W, H)`` of an image file's bytes ``data`` from their header, within ``max_pixels``."""
    size = header_size(data) if data.size else None
    if size is None:
        raise ImageFileError(path, "not a decodable image")
    try:
        check_pixels(size, max_pixels)
    except ValueError as e:
        raise ImageFileError(path, f"{e} (--max-pixels raises it)") from e
    return size


def image_file_size(path: str | Path, max_pixels: int = MAX_PIXELS) -> tuple[int, int]:
    """``(W, H)`` of an image file from its header (nothing decoded), within ``max_pixels``."""
    return checked_size(path, image_file_bytes(path), max_pixels)


def decode_image_file(
    path: str | Path, data: np.ndarray, max_pixels: int = MAX_PIXELS, color: str = "rgb"
) -> np.ndarray:
    """An image file's bytes ``data`` -> ``(H, W, 3)`` uint8, checked as :func:`read_image_file` does."""
    size = checked_size(path, data, max_pixels)
    image = cv2.imdecode(data, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if image is None or (image.shape[1], image.shape[0]) != size:
        raise ImageFileError(path, "not a decodable image")
    return image if color == "bgr" else np.ascontiguousarray(image[..., ::-1])


def read_image_file(path: str | Path, max_pixels: int = MAX_PIXELS, color: str = "rgb") -> np.ndarray:
    """An image file -> ``(H, W, 3)`` uint8 in ``color`` order (``"rgb"`` or OpenCV's ``"bgr"``; grey replicated,
    alpha dropped, EXIF orientation ignored: boxes and intrinsics refer to the stored pixel grid), its size read
    from the header and checked first."""
    return decode_image_file(path, image_file_bytes(path), max_pixels, color)
