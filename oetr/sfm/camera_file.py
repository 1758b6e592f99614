"""Known intrinsics for ``oetr reconstruct --cameras``, in one of two plain-text forms.

* **One line per image**, hloc's "queries with intrinsics" format: ``name MODEL WIDTH HEIGHT params...``
  with ``MODEL`` ``SIMPLE_PINHOLE`` (``f cx cy``) or ``PINHOLE`` (``fx fy cx cy``), COLMAP's pixel
  convention (the principal point of a ``W x H`` image centred at ``(W / 2, H / 2)``). Every image to
  reconstruct needs a line, and one only (a second line for an image is refused, naming both); lines of other
  images are ignored but checked. ``#`` starts a comment.
* **One 3x3 matrix** (9 numbers, e.g. the ``K.txt`` of a calibrated collection), the intrinsics of every
  image, which must then all be of one size.

Either form is refused, naming the file (and the line, in the first form), unless: ``1 <= W, H <=``
:data:`MAX_SIDE` px; each focal length within :data:`FOCAL_RANGE` times the image's long side (fields of view
between 0.6 and 169 degrees along it); the principal point within one image size of the image, ``-W <= cx <= 2 W``
and ``-H <= cy <= 2 H`` (a crop of a larger image may move it outside, a value further out is a typo or another
image's camera); no skew.

Known cameras are pinhole without distortion and kept fixed in bundle adjustment
(:func:`oetr.sfm.reconstruct`). Models with distortion are refused: undistort the images first.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from oetr.geometry.cameras import Camera

PARAMS = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4}  # number of parameters of each accepted model
MAX_SIDE = 65_535  # px: JPEG's largest side; a larger W or H is a typo
FOCAL_RANGE = (0.05, 100.0)  # focal lengths over the long side: 169 to 0.6 degrees of view along it


def _matrix(values: list[float]) -> np.ndarray:
    return np.array(values, np.float64).reshape(3, 3)


def _line_camera(path: Path, number: int, fields: list[str]) -> Camera:
    where = f"{path}:{number}"
    if len(fields) < 4:
        raise ValueError(f"{where}: expected 'name MODEL WIDTH HEIGHT params...', got {' '.join(fields)!r}")
    model, size, params = fields[1], fields[2:4], fields[4:]
    if model not in PARAMS:
        raise ValueError(f"{where}: camera model {model}: only {' and '.join(PARAMS)} (undistort the images first)")
    if len(params) != PARAMS[model]:
        raise ValueError(f"{where}: {model} takes {PARAMS[model]} parameters, got {len(params)}")
    try:
        width, height = (int(v) for v in size)
        values = [float(v) for v in params]
    except ValueError:
        raise ValueError(f"{where}: not numbers: {' '.join(fields[2:])}") from None
    fx, fy, cx, cy = (values[0], values[0], *values[1:]) if model == "SIMPLE_PINHOLE" else values
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    if problem := _size_problem(width, height) or _intrinsics_problem(K, width, height):
        raise ValueError(f"{where}: {problem}")
    return Camera(K, width, height)


def _size_problem(width: int, height: int) -> str | None:
    """Why a ``width x height`` image size (px) cannot be, or ``None``."""
    if not (1 <= width <= MAX_SIDE and 1 <= height <= MAX_SIDE):
        return f"image size {width}x{height}: each side must be in [1, {MAX_SIDE}] px"
    return None


def _intrinsics_problem(K: np.ndarray, width: int, height: int) -> str | None:
    """Why ``K`` cannot be the intrinsics of a ``width x height`` px image (module docstring's bounds), or ``None``."""
    # the skew tolerance and the exact last row are those of the database's PINHOLE cameras (oetr.sfm.database)
    if not np.isfinite(K).all() or abs(K[0, 1]) > 1e-9 * abs(K[0, 0]) or K[1, 0] or not np.array_equal(K[2], [0, 0, 1]):
        return "not a pinhole intrinsics matrix (finite numbers, no skew, last row 0 0 1)"
    low, high = (bound * max(width, height) for bound in FOCAL_RANGE)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not (low <= fx <= high and low <= fy <= high):
        return (
            f"focal lengths {fx:g}, {fy:g} px: each must be in [{low:g}, {high:g}] px "
            f"({FOCAL_RANGE[0]:g} to {FOCAL_RANGE[1]:g} times the long side of {width}x{height})"
        )
    if not (-width <= cx <= 2 * width and -height <= cy <= 2 * height):
        return (
            f"principal point ({cx:g}, {cy:g}) px: beyond one image size of the {width}x{height} image "
            f"(cx in [{-width}, {2 * width}], cy in [{-height}, {2 * height}])"
        )
    return None


def read_cameras(path: str | Path, sizes: Mapping[str, tuple[int, int]]) -> dict[str, Camera]:
    """``{name: Camera}`` for every image of ``sizes`` (``{name: (W, H)}``, the images' real sizes) from
    ``path`` (either form of the module docstring).

    Raises:
        ValueError: an unreadable file, a malformed line or one outside the module docstring's bounds (naming
            it), a second line for an image (naming both), an image without a camera, or a camera whose size is
            not its image's.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: cannot read the cameras file ({getattr(e, 'strerror', None) or e})") from e
    lines = [(n, line.split("#")[0].split()) for n, line in enumerate(text.splitlines(), 1)]
    lines = [(n, fields) for n, fields in lines if fields]
    numbers = [v for _, fields in lines for v in fields]
    if len(numbers) == 9 and all(_is_number(v) for v in numbers):
        return _one_matrix(path, _matrix([float(v) for v in numbers]), sizes)
    return _for_images(path, _line_cameras(path, lines), sizes)


def _line_cameras(path: Path, lines: list[tuple[int, list[str]]]) -> dict[str, Camera]:
    """``{name: Camera}`` of the numbered lines of the one-line-per-image form; a name on two lines is refused
    (which line should win is the user's to say)."""
    cameras, first_line = {}, {}
    for number, fields in lines:
        camera = _line_camera(path, number, fields)
        name = fields[0]
        if name in first_line:
            raise ValueError(f"{path}:{number}: a second camera for {name} (the first is {path}:{first_line[name]})")
        cameras[name], first_line[name] = camera, number
    return cameras


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _one_matrix(path: Path, K: np.ndarray, sizes: Mapping[str, tuple[int, int]]) -> dict[str, Camera]:
    """Every image's camera from one matrix ``K``, checked against the images' one size."""
    distinct = sorted(set(sizes.values()))
    if len(distinct) > 1:
        shown = ", ".join(f"{w}x{h}" for w, h in distinct[:3])
        raise ValueError(f"{path}: one matrix for images of several sizes ({shown}); give a line per image")
    if distinct and (problem := _intrinsics_problem(K, *distinct[0])):
        raise ValueError(f"{path}: {problem}")
    return {name: Camera(K, *size) for name, size in sizes.items()}


def _for_images(path: Path, cameras: dict[str, Camera], sizes: Mapping[str, tuple[int, int]]) -> dict[str, Camera]:
    missing = [name for name in sizes if name not in cameras]
    if missing:
        raise ValueError(f"{path}: no camera for {len(missing)} image(s), e.g. {missing[0]}")
    for name, size in sizes.items():
        if cameras[name].size != tuple(size):
            w, h = cameras[name].size
            raise ValueError(f"{path}: the camera of {name} is {w}x{h}, the image {size[0]}x{size[1]}")
    return {name: cameras[name] for name in sizes}
