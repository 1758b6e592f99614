"""Reading images and depth maps, with the checks that turn bad files into clear errors.

Every reader raises :class:`~datagen.errors.BadInputError` naming the file and the problem; callers
decide whether that stops the run or becomes a counted skip.
"""

from __future__ import annotations

import struct
from pathlib import Path

import cv2
import h5py
import numpy as np

from datagen.errors import BadInputError

# A background/foreground mask stored as a MegaDepth ".h5" holds a handful of distinct integer
# values; metric depth holds thousands of fractional ones. D2-Net used "file < 100 KB" as a proxy.
ORDINAL_MAX_DISTINCT_VALUES = 8
_DISTINCT_SAMPLE = 65536

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".ppm", ".bmp", ".tif", ".tiff"}
_JPEG_SOF_MARKERS = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def image_size(path: str | Path) -> tuple[int, int]:
    """Size ``(W, H)`` of an image file, read from the JPEG/PNG header when possible.

    Falls back to a full decode for other formats. Raises ``BadInputError`` when the file is
    missing or not an image.
    """
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(64 * 1024)
    except OSError as e:
        raise BadInputError(path, f"cannot read image ({e.strerror})", "missing-image") from e
    if head[:8] == b"\x89PNG\r\n\x1a\n" and len(head) >= 24:
        width, height = struct.unpack(">II", head[16:24])
        return int(width), int(height)
    if head[:2] == b"\xff\xd8":
        size = _jpeg_size(path)
        if size is not None:
            return size
    image = read_image(path)
    return image.shape[1], image.shape[0]


def _jpeg_size(path: Path) -> tuple[int, int] | None:
    """Walk the JPEG markers up to the first start-of-frame; ``None`` when not found."""
    with open(path, "rb") as f:
        f.read(2)
        while True:
            marker = f.read(2)
            if len(marker) < 2 or marker[0] != 0xFF:
                return None
            kind = marker[1]
            if kind in (0xD8, 0x01) or 0xD0 <= kind <= 0xD7:
                continue
            length_bytes = f.read(2)
            if len(length_bytes) < 2:
                return None
            (length,) = struct.unpack(">H", length_bytes)
            if kind in _JPEG_SOF_MARKERS:
                frame = f.read(5)
                if len(frame) < 5:
                    return None
                height, width = struct.unpack(">HH", frame[1:5])
                return int(width), int(height)
            f.seek(length - 2, 1)


def read_image(path: str | Path, expected_size: tuple[int, int] | None = None) -> np.ndarray:
    """Decode an image file to RGB.

    Args:
        path: image file (any format OpenCV reads).
        expected_size: ``(W, H)`` the image must have (e.g. the SfM camera's size), or ``None``.

    Returns:
        ``(H, W, 3)`` uint8 RGB. Grey images are replicated to three channels and an alpha channel
        is dropped (OpenCV's ``IMREAD_COLOR``). EXIF orientation is ignored on purpose: SfM tools
        calibrate the stored pixel grid, not the rotated display.

    Raises:
        BadInputError: missing/unreadable file, truncated JPEG, undecodable data, wrong size.
    """
    path = Path(path)
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except (OSError, ValueError) as e:
        raise BadInputError(path, "cannot read image file", "missing-image") from e
    if data.size == 0:
        raise BadInputError(path, "image file is empty", "bad-image")
    if data[:2].tobytes() == b"\xff\xd8" and not _jpeg_has_end_marker(data):
        raise BadInputError(path, "truncated JPEG (no end-of-image marker)", "truncated-jpeg")
    bgr = cv2.imdecode(data, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if bgr is None:
        raise BadInputError(path, "not a decodable image", "bad-image")
    if expected_size is not None and (bgr.shape[1], bgr.shape[0]) != tuple(expected_size):
        raise BadInputError(
            path,
            f"image is {bgr.shape[1]}x{bgr.shape[0]} but its camera says {expected_size[0]}x{expected_size[1]}",
            "image-size-mismatch",
        )
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _jpeg_has_end_marker(data: np.ndarray) -> bool:
    """True when the JPEG ends with FFD9, ignoring trailing padding some writers append."""
    tail = data[-4096:].tobytes().rstrip(b"\x00\r\n ")
    return tail.endswith(b"\xff\xd9")


def write_image(path: str | Path, rgb: np.ndarray, jpeg_quality: int = 95) -> None:
    """Write an RGB ``(H, W, 3)`` uint8 image; the format follows the suffix."""
    path = Path(path)
    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if path.suffix.lower() in (".jpg", ".jpeg") else []
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params):
        raise BadInputError(path, "cannot write image", "write-failed")


def read_depth_h5(path: str | Path, expected_hw: tuple[int, int] | None = None, dataset: str = "depth"):
    """Read a MegaDepth-style depth map: HDF5 file with a float ``depth`` dataset, 0 = invalid.

    Returns ``(H, W)`` float32 z-depth in scene units, checked by :func:`check_depth`.
    """
    path = Path(path)
    try:
        with h5py.File(path, "r") as f:
            if dataset not in f:
                found = ", ".join(sorted(f.keys())) or "nothing"
                raise BadInputError(path, f"no '{dataset}' dataset (found: {found})", "no-depth-dataset")
            depth = np.asarray(f[dataset])
    except FileNotFoundError as e:
        raise BadInputError(path, "depth file does not exist", "missing-depth") from e
    except OSError as e:
        raise BadInputError(path, f"not a readable HDF5 file ({e})", "bad-depth") from e
    return check_depth(depth, path, expected_hw)


def read_colmap_depth(path: str | Path, expected_hw: tuple[int, int] | None = None) -> np.ndarray:
    """Read a COLMAP ``stereo/depth_maps/*.bin`` file (``W&H&C&`` header, float32, x fastest).

    Returns ``(H, W)`` float32 z-depth, checked by :func:`check_depth`.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise BadInputError(path, "cannot read depth file", "missing-depth") from e
    parts = raw[:64].split(b"&", 3)
    try:
        width, height, channels = (int(p) for p in parts[:3])
    except ValueError as e:
        raise BadInputError(path, "not a COLMAP depth map (bad 'W&H&C&' header)", "bad-depth") from e
    offset = sum(len(p) + 1 for p in parts[:3])
    expected_bytes = width * height * channels * 4
    if channels != 1 or len(raw) - offset != expected_bytes:
        raise BadInputError(
            path,
            f"COLMAP depth map header says {width}x{height}x{channels} but holds {len(raw) - offset} bytes of data",
            "bad-depth",
        )
    depth = np.frombuffer(raw, dtype="<f4", count=width * height, offset=offset).reshape(height, width)
    return check_depth(depth.copy(), path, expected_hw)


def check_depth(depth: np.ndarray, path: str | Path, expected_hw: tuple[int, int] | None) -> np.ndarray:
    """Validate a loaded depth map and return it as ``(H, W)`` float32.

    Rejected: wrong rank or size, non-float data, NaN/inf, negative values, no valid pixel, and
    ordinal (background/foreground) masks that MegaDepth stores in place of some depth maps.
    """
    if depth.ndim == 3 and depth.shape[-1] == 1:
        depth = depth[..., 0]
    if depth.ndim != 2:
        raise BadInputError(path, f"depth must be a 2-D array, got shape {depth.shape}", "bad-depth")
    if expected_hw is not None and depth.shape != tuple(expected_hw):
        raise BadInputError(
            path,
            f"depth is {depth.shape[1]}x{depth.shape[0]} but the image is {expected_hw[1]}x{expected_hw[0]}",
            "depth-size-mismatch",
        )
    if not np.issubdtype(depth.dtype, np.floating):
        raise BadInputError(path, f"depth must be floating point, got {depth.dtype}", "bad-depth")
    depth = depth.astype(np.float32, copy=False)
    finite = np.isfinite(depth)
    if not finite.all():
        raise BadInputError(path, f"depth holds {int((~finite).sum())} NaN/inf values", "nonfinite-depth")
    if (depth < 0).any():
        raise BadInputError(path, f"depth holds {int((depth < 0).sum())} negative values", "negative-depth")
    valid = depth[depth > 0]
    if valid.size == 0:
        raise BadInputError(path, "depth has no valid (positive) pixel", "empty-depth")
    sample = valid[:: max(1, valid.size // _DISTINCT_SAMPLE)]
    distinct = np.unique(sample).size
    integral = bool(np.all(sample == np.round(sample)))
    if integral and distinct <= ORDINAL_MAX_DISTINCT_VALUES and valid.size > ORDINAL_MAX_DISTINCT_VALUES:
        raise BadInputError(
            path,
            f"looks like an ordinal (foreground/background) mask, not metric depth ({distinct} distinct values)",
            "ordinal-depth",
        )
    return depth


def write_depth_h5(path: str | Path, depth: np.ndarray) -> None:
    """Write ``(H, W)`` float32 depth as a MegaDepth ``.h5`` (dataset ``depth``, 0 = invalid)."""
    with h5py.File(path, "w") as f:
        f.create_dataset("depth", data=depth.astype(np.float32), compression="gzip", compression_opts=1)
