"""Known intrinsics for ``oetr reconstruct --cameras``, in one of two plain-text forms.

* **One line per image**, hloc's "queries with intrinsics" format: ``name MODEL WIDTH HEIGHT params...``
  with ``MODEL`` ``SIMPLE_PINHOLE`` (``f cx cy``) or ``PINHOLE`` (``fx fy cx cy``), COLMAP's pixel
  convention (the principal point of a ``W x H`` image centred at ``(W / 2, H / 2)``). Every image to
  reconstruct needs a line; lines of other images are ignored. ``#`` starts a comment.
* **One 3x3 matrix** (9 numbers, e.g. the ``K.txt`` of a calibrated collection), the intrinsics of every
  image, which must then all be of one size.

Known cameras are pinhole without distortion and kept fixed in bundle adjustment
(:func:`oetr.sfm.reconstruct`). Models with distortion are refused: undistort the images first.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from oetr.geometry.cameras import Camera

PARAMS = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4}  # number of parameters of each accepted model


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
    if width < 1 or height < 1 or not np.isfinite(values).all() or min(fx, fy) <= 0:
        raise ValueError(f"{where}: a size of at least 1 px and positive, finite focal lengths needed")
    return Camera(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]]), width, height)


def read_cameras(path: str | Path, sizes: Mapping[str, tuple[int, int]]) -> dict[str, Camera]:
    """``{name: Camera}`` for every image of ``sizes`` (``{name: (W, H)}``, the images' real sizes) from
    ``path`` (either form of the module docstring).

    Raises:
        ValueError: an unreadable file, a malformed line (naming it), an image without a camera, or a
            camera whose size is not its image's.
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
    cameras = {fields[0]: _line_camera(path, n, fields) for n, fields in lines}
    return _for_images(path, cameras, sizes)


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _one_matrix(path: Path, K: np.ndarray, sizes: Mapping[str, tuple[int, int]]) -> dict[str, Camera]:
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
        raise ValueError(f"{path}: not an intrinsics matrix (positive focal lengths, last row 0 0 1)")
    distinct = sorted(set(sizes.values()))
    if len(distinct) > 1:
        shown = ", ".join(f"{w}x{h}" for w, h in distinct[:3])
        raise ValueError(f"{path}: one matrix for images of several sizes ({shown}); give a line per image")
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
