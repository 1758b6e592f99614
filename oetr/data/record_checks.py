"""The checks every pair record passes before anything reads it: shards are untrusted input.

Shards travel between people and machines (``pipe:`` and URLs are read too), so a record is checked
field by field before training, evaluation, ``datagen show``/``stats`` or the box report use it:
types and shapes, finite numbers, a camera matrix with positive focal lengths, a rigid ``T_0to1``
(``R^T R = I``, ``det R = +1``), boxes inside their images, a key of safe characters (it names
files). :func:`check_record` raises ``ValueError`` naming the first problem; readers count it as a
skipped sample.
"""

from __future__ import annotations

import math
import re

import numpy as np

# Keys name files (match pictures, cache entries): letters, digits, '-' and '_' only, bounded length.
SAFE_KEY = re.compile(r"[A-Za-z0-9_-]{1,200}")
MAX_SIDE = 1 << 16  # pixels: an image or depth map side beyond this is not a real record
ROTATION_TOLERANCE = 1e-3  # R^T R = I to this (records hold rounded float64, pairs files 5 decimals)
BOX_TOLERANCE = 0.5  # pixels a box may reach past its image (rounding)
GT_KINDS = ("dense", "points", "sparse")
DEPTH_GT_KINDS = ("dense", "points")  # labelled by depth reprojection: the shard stores the depth


def _number(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{name} {value!r:.60} is not a finite number")
    return float(value)


def _numbers(value, shape: tuple[int, ...], name: str) -> np.ndarray:
    """A nested list of finite numbers of exactly ``shape``."""

    def flat(v, dims):
        if not dims:
            return [_number(v, name)]
        if not isinstance(v, list) or len(v) != dims[0]:
            raise ValueError(f"{name} is not a {'x'.join(map(str, shape))} array of numbers")
        return [x for item in v for x in flat(item, dims[1:])]

    return np.array(flat(value, shape), np.float64).reshape(shape)


def _size(value, name: str) -> tuple[int, int]:
    if not (
        isinstance(value, list)
        and len(value) == 2
        and all(isinstance(v, int) and not isinstance(v, bool) and 0 < v <= MAX_SIDE for v in value)
    ):
        raise ValueError(f"{name} {value!r:.60} is not a [W, H] pair of integers in 1..{MAX_SIDE}")
    return value[0], value[1]


def check_camera_matrix(K: np.ndarray, name: str, tolerance: float = 1e-6) -> None:
    """``(3, 3)`` finite, last row ``0 0 1``, positive focal lengths; raises ``ValueError``."""
    if not (np.isfinite(K).all() and np.allclose(K[2], [0, 0, 1], atol=tolerance) and K[0, 0] > 0 and K[1, 1] > 0):
        raise ValueError(f"{name} is not a camera matrix (last row 0 0 1, positive focal lengths)")


def check_rigid(T: np.ndarray, name: str = "T_0to1", tolerance: float = ROTATION_TOLERANCE) -> None:
    """``(4, 4)`` finite, last row ``0 0 0 1``, a rotation (``R^T R = I``, ``det R = +1``, no reflection)
    and a translation; raises ``ValueError``."""
    R = T[:3, :3]
    rigid = (
        np.isfinite(T).all()
        and np.allclose(T[3], [0, 0, 0, 1], atol=tolerance)
        and np.allclose(R.T @ R, np.eye(3), atol=tolerance)
        and np.linalg.det(R) > 0
    )
    if not rigid:
        raise ValueError(f"{name} is not a rigid transform (a rotation with det +1, a translation, last row 0 0 0 1)")


def check_box(box: np.ndarray, size: tuple[int, int], name: str) -> None:
    """A non-empty xyxy box inside the ``(W, H)`` image (up to :data:`BOX_TOLERANCE`); raises ``ValueError``."""
    x0, y0, x1, y1 = box
    w, h = size
    inside = -BOX_TOLERANCE <= x0 < x1 <= w + BOX_TOLERANCE and -BOX_TOLERANCE <= y0 < y1 <= h + BOX_TOLERANCE
    if not inside:
        raise ValueError(f"{name} {box.tolist()} is not a non-empty box inside its {w}x{h} image")


def file_stem(text: str) -> str:
    """``text`` made safe to name a file inside a folder: anything but letters, digits, ``-`` and ``_``
    becomes ``-`` (so no separators, dots or ``..``), at most 200 characters."""
    return re.sub(r"[^A-Za-z0-9_-]", "-", text)[:200] or "-"


def check_key(key) -> None:
    """A sample key: 1 to 200 letters, digits, ``-`` or ``_`` (no dots, separators or path parts)."""
    if not isinstance(key, str) or not SAFE_KEY.fullmatch(key):
        raise ValueError(f"key {key!r:.60} is not 1-200 letters, digits, '-' or '_'")


def check_record(data: dict) -> None:
    """Check the fields of a pair record (the JSON object of :class:`oetr.data.records.PairRecord`).

    Raises:
        ValueError: the first problem, naming the field.
    """
    check_key(data["key"])
    for name in ("scene", "split", "image0", "image1"):
        if not isinstance(data[name], str):
            raise ValueError(f"{name} {data[name]!r:.60} is not a string")
    if data["gt"] not in GT_KINDS:
        raise ValueError(f"gt {data['gt']!r:.60} is not one of {GT_KINDS}")
    sizes = _size(data["size0"], "size0"), _size(data["size1"], "size1")
    for k in (0, 1):
        check_camera_matrix(_numbers(data[f"K{k}"], (3, 3), f"K{k}"), f"K{k}")
        check_box(_numbers(data[f"box{k}"], (4,), f"box{k}"), sizes[k], f"box{k}")
    check_rigid(_numbers(data["T_0to1"], (4, 4), "T_0to1"))
    for name in ("overlap0", "overlap1", "overlap"):
        if not 0 <= _number(data[name], name) <= 1:
            raise ValueError(f"{name} {data[name]} is not in [0, 1]")
    if _number(data["scale_ratio"], "scale_ratio") < 1:
        raise ValueError(f"scale_ratio {data['scale_ratio']} is below 1")
    if data["gt"] in DEPTH_GT_KINDS:
        for k in (0, 1):
            _size(data.get(f"depth_size{k}"), f"depth_size{k}")
            if _number(data.get(f"depth_unit{k}", 1.0), f"depth_unit{k}") <= 0:
                raise ValueError(f"depth_unit{k} {data[f'depth_unit{k}']} is not positive")
        tolerance = data.get("depth_tolerance")
        if tolerance is not None and not 0 < _number(tolerance, "depth_tolerance") < 1:
            raise ValueError(f"depth_tolerance {tolerance} is not in (0, 1)")
    points = data.get("covisible_points", 0)
    if isinstance(points, bool) or not isinstance(points, int) or points < 0:
        raise ValueError(f"covisible_points {points!r:.60} is not a count")
