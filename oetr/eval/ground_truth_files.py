"""Pairs files of the field, one pair a line: SuperGlue's and the official OETR code's assets.

Fields are separated by white space; blank lines and lines starting with ``#`` are ignored; the
format is told by the number of fields:

* SuperGlue (38): ``name0 name1 rot0 rot1 K0(9) K1(9) T_0to1(16)``, matrices row-major. ``rot`` is
  a number of quarter turns, 0 to 3, applied as SuperGlue does: the image is turned
  counter-clockwise (``np.rot90``) before matching and its intrinsics and pose turn with it, so
  that the ground truth describes the turned images (:func:`turned_camera`). No boxes.
* OETR assets (44): ``name0 name1 K0(9) K1(9) T_0to1(16) box0(4) box1(4)``, boxes xyxy in image
  pixels (this package's convention, ``(0, 0)`` the top-left corner of the top-left pixel; the
  files of the official OETR code hold the index of the last pixel as ``x1``/``y1``, one pixel
  short of that, which changes nothing measurable).

Names are image paths relative to the images folder. ``T_0to1`` maps camera-0 coordinates to
camera-1 coordinates; ``K`` is the pinhole matrix of the image file as stored (pixels as COLMAP:
``(0, 0)`` is the top-left corner of the top-left pixel).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np

from oetr.data.images import MAX_PIXELS, ImageFileError, checked_size, decode_image_file, image_file_bytes
from oetr.data.record_checks import check_camera_matrix, check_rigid, file_stem
from oetr.eval.cache import encoded_digest
from oetr.eval.pair_stream import (
    UNREADABLE_IMAGE,
    EncodedImages,
    InputError,
    Pair,
    PairInput,
    Skipped,
    UndecodableError,
)
from oetr.geometry.cameras import Camera, PairGeometry, Pose
from oetr.utils.text_fields import pairs_file_fields

SUPERGLUE = "superglue"
OETR_ASSETS = "oetr-assets"
FIELD_COUNTS = {38: SUPERGLUE, 44: OETR_ASSETS}
FORMAT_FIELDS = {
    SUPERGLUE: "name0 name1 rot0 rot1 K0(9) K1(9) T_0to1(16)",
    OETR_ASSETS: "name0 name1 K0(9) K1(9) T_0to1(16) box0(4) box1(4)",
}
# A stored matrix is rounded (the SuperGlue files keep 5 decimals): this much is tolerated.
MATRIX_TOLERANCE = 1e-3
ROTATION_TEXT_TOLERANCE = 1e-2


@dataclass(frozen=True)
class PairLine:
    """One parsed line of a pairs file.

    Attributes:
        line: 1-based line number; name0, name1: image paths relative to the images folder.
        rotation0, rotation1: counter-clockwise quarter turns (SuperGlue format; 0 otherwise).
        K0, K1: ``(3, 3)``; T_0to1: ``(4, 4)``; box0, box1: ``(4,)`` xyxy or ``None`` (SuperGlue).
    """

    line: int
    name0: str
    name1: str
    rotation0: int
    rotation1: int
    K0: np.ndarray
    K1: np.ndarray
    T_0to1: np.ndarray
    box0: np.ndarray | None
    box1: np.ndarray | None


def parse_pairs_file(path: str | Path) -> tuple[str, list[PairLine]]:
    """Read a pairs file: its format (:data:`SUPERGLUE` or :data:`OETR_ASSETS`, told by the first
    pair line, which every other line must follow) and its lines.

    Raises:
        InputError: an unreadable or empty file, or a malformed line (``"FILE:LINE: ..."``).
    """
    path = Path(path)
    fmt, lines = None, []
    for number, fields in pairs_file_fields(path, InputError):
        if fmt is None:
            fmt = FIELD_COUNTS.get(len(fields))
            if fmt is None:
                raise InputError(
                    f"{path}:{number}: {len(fields)} fields; a SuperGlue line has 38 "
                    f"({FORMAT_FIELDS[SUPERGLUE]}), an OETR-assets line 44 ({FORMAT_FIELDS[OETR_ASSETS]})"
                )
        lines.append(parse_pairs_line(fields, fmt, f"{path}:{number}", number))
    if not lines:
        raise InputError(f"{path}: no pairs in the pairs file")
    return fmt, lines


def parse_pairs_line(fields: list[str], fmt: str, where: str, number: int = 0) -> PairLine:
    """One line's fields in format ``fmt``; ``where`` (``"FILE:LINE"``) starts every error message.

    Raises:
        InputError: a wrong field count, a field that is not a finite number, a rotation that is
            not 0..3, an intrinsics or pose matrix that is not one, an empty box.
    """
    expected = 38 if fmt == SUPERGLUE else 44
    if len(fields) != expected:
        raise InputError(f"{where}: {len(fields)} fields, expected {expected} ({fmt} format: {FORMAT_FIELDS[fmt]})")
    name0, name1 = fields[:2]
    numbers = []
    for index, field in enumerate(fields[2:], 3):
        try:
            value = float(field)
        except ValueError:
            value = math.nan
        if not math.isfinite(value):
            raise InputError(f"{where}: field {index} ({field!r}) is not a finite number")
        numbers.append(value)
    values = np.array(numbers)
    rotations = (0, 0)
    if fmt == SUPERGLUE:
        if not all(v in (0, 1, 2, 3) for v in values[:2]):
            raise InputError(f"{where}: rotations must be 0, 1, 2 or 3 quarter turns, got {fields[2]} {fields[3]}")
        rotations, values = (int(values[0]), int(values[1])), values[2:]
    K0, K1, T = values[:9].reshape(3, 3), values[9:18].reshape(3, 3), values[18:34].reshape(4, 4)
    try:  # the same checks as shard records, with the tolerance of rounded text
        check_camera_matrix(K0, "K0", MATRIX_TOLERANCE)
        check_camera_matrix(K1, "K1", MATRIX_TOLERANCE)
        check_rigid(T, "T_0to1", ROTATION_TEXT_TOLERANCE)
    except ValueError as e:
        raise InputError(f"{where}: {e}") from e
    boxes = (None, None)
    if fmt == OETR_ASSETS:
        boxes = values[34:38], values[38:42]
        for name, box in zip(("box0", "box1"), boxes, strict=True):
            if not (box[0] < box[2] and box[1] < box[3]):
                raise InputError(f"{where}: {name} {box.tolist()} is not a non-empty x0 y0 x1 y1 box")
    return PairLine(number, name0, name1, *rotations, K0, K1, T, *boxes)


def pair_key(name0: str, name1: str) -> str:
    """``<stem0>_<stem1>`` made a safe file stem (:func:`oetr.data.record_checks.file_stem`)."""
    return file_stem(f"{Path(name0).stem}_{Path(name1).stem}")


def turned_camera(K: np.ndarray, size: tuple[int, int], turns: int) -> tuple[Camera, Pose]:
    """The camera of a ``(W, H)`` image with intrinsics ``K`` once turned ``turns`` quarter turns
    counter-clockwise (``np.rot90``), and the turn of the camera frame (see
    :meth:`oetr.geometry.cameras.Camera.rot90`)."""
    return Camera(K, *size).rot90(turns)


def turned_image(image: np.ndarray, turns: int) -> np.ndarray:
    """``image`` turned ``turns`` quarter turns counter-clockwise, as :func:`turned_camera` turns its camera."""
    return np.ascontiguousarray(np.rot90(image, turns % 4))


def _unique_keys(lines: list[PairLine]) -> list[str]:
    keys, seen = [], set()
    for line in lines:
        key = pair_key(line.name0, line.name1)
        if key in seen:
            key = f"{key}_L{line.line}"
        seen.add(key)
        keys.append(key)
    return keys


def open_pairs_file(pairs: str | Path, images: str | Path, max_pixels: int = MAX_PIXELS) -> PairInput:
    """A pairs file (either format) over the images under ``images``; an image of more than
    ``max_pixels`` pixels (read from its header) skips its pair, as an undecodable one does.

    Every named image must exist (checked here, before anything is matched); one that exists but
    does not decode skips its pair (:data:`UNREADABLE_IMAGE`).

    Raises:
        InputError: see :func:`parse_pairs_file`; a missing images folder or image files.
    """
    pairs, images = Path(pairs), Path(images)
    fmt, lines = parse_pairs_file(pairs)
    if not images.is_dir():
        raise InputError(f"{images}: no such images folder")
    names = list(dict.fromkeys(n for line in lines for n in (line.name0, line.name1)))
    missing = [n for n in names if not (images / n).is_file()]
    if missing:
        raise InputError(
            f"{images}: {len(missing)} of the {len(names)} images named in {pairs} are missing, "
            f"e.g. {missing[0]} (line {next(ln.line for ln in lines if missing[0] in (ln.name0, ln.name1))})"
        )

    def read() -> Iterator[Pair | Skipped]:
        for key, line in zip(_unique_keys(lines), lines, strict=True):
            names, turns = (line.name0, line.name1), (line.rotation0, line.rotation1)
            try:
                encoded = [_encoded_image(images / name, max_pixels) for name in names]
            except ImageFileError as e:
                yield Skipped(key, UNREADABLE_IMAGE, str(e))
                continue
            (camera0, turn0), (camera1, turn1) = (
                turned_camera(K, size, t) for K, (_, size), t in zip((line.K0, line.K1), encoded, turns, strict=True)
            )
            geometry = PairGeometry(camera0, camera1, turn1 @ Pose(line.T_0to1) @ turn0.inv())
            digest = encoded_digest(*((data, t) for (data, _), t in zip(encoded, turns, strict=True)))
            decode = partial(_decode, key, [images / n for n in names], encoded, turns, max_pixels)
            pair_images = EncodedImages((camera0.size, camera1.size), digest, decode)
            yield Pair.encoded(key, line.name0, line.name1, pair_images, geometry, line.box0, line.box1)

    count = f"{len(lines)} pair" + ("s" if len(lines) != 1 else "")
    description = f"{pairs} ({fmt} format, {count}, images in {images})"
    return PairInput(description, read(), len(lines), has_boxes=fmt == OETR_ASSETS)


def _encoded_image(path: Path, max_pixels: int) -> tuple[np.ndarray, tuple[int, int]]:
    """The bytes of an image file and its ``(W, H)`` from the header; :class:`~oetr.data.images.ImageFileError`
    for a file that cannot be read, is not an image whose size Pillow reads, or has more than ``max_pixels``
    pixels."""
    data = image_file_bytes(path)
    return data, checked_size(path, data, max_pixels)


def _decode(key: str, paths: list[Path], encoded: list, turns: tuple[int, int], max_pixels: int):
    """Both images of a pair decoded and turned; :class:`UndecodableError` for one that does not decode
    (to the size of its header)."""
    decoded = []
    for path, (data, _), t in zip(paths, encoded, turns, strict=True):
        try:
            image = decode_image_file(path, data, max_pixels)
        except ImageFileError as e:
            raise UndecodableError(Skipped(key, UNREADABLE_IMAGE, str(e))) from e
        decoded.append(turned_image(image, t))
    return decoded[0], decoded[1]
