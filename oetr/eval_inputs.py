"""The image pairs ``oetr evaluate`` reads: datagen shards, SuperGlue pairs files, OETR-assets pairs files.

Every input becomes a stream of :class:`Pair` (images decoded, ground truth for those images) or
:class:`Skipped` (a pair that cannot be used: an undecodable image, a broken shard sample), wrapped
in a :class:`PairInput` that also says how many pairs to expect and whether they carry boxes.

**Shards** (:func:`open_shards`): what ``datagen build`` writes. The field names follow
``datagen/schema.py`` (read here as data: ``oetr`` does not import ``datagen``): a sample holds
``<key>.image0.jpg``, ``<key>.image1.jpg`` and ``<key>.meta.json`` with ``key``, ``image0``,
``image1``, ``size0``, ``size1`` (``[W, H]`` as stored), ``K0``, ``K1`` (for the stored images),
``T_0to1`` and ``box0``, ``box1`` (xyxy, stored-image pixels); a build folder's ``manifest.json``
lists its shards under ``splits.<split>.shards`` (relative to the folder) and their count under
``splits.<split>.pairs``.

**Pairs files** (:func:`open_pairs_file`), one pair a line, fields separated by white space, blank
lines and lines starting with ``#`` ignored; the format is told by the number of fields:

* SuperGlue (38): ``name0 name1 rot0 rot1 K0(9) K1(9) T_0to1(16)``, matrices row-major. ``rot`` is
  a number of quarter turns, 0 to 3, applied as SuperGlue does: the image is turned
  counter-clockwise (``np.rot90``) before matching and its intrinsics and pose turn with it, so
  that the ground truth describes the turned images (:func:`rotate_view`). No boxes.
* OETR assets (44): ``name0 name1 K0(9) K1(9) T_0to1(16) box0(4) box1(4)``, boxes xyxy in image
  pixels (this package's convention, ``(0, 0)`` the top-left corner of the top-left pixel; the
  files of the official OETR code hold the index of the last pixel as ``x1``/``y1``, one pixel
  short of that, which changes nothing measurable).

Names are image paths relative to the images folder. ``T_0to1`` maps camera-0 coordinates to
camera-1 coordinates; ``K`` is the pinhole matrix of the image file as stored (pixels as COLMAP:
``(0, 0)`` is the top-left corner of the top-left pixel).
"""

from __future__ import annotations

import glob
import json
import math
import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

# cv2 before anything that may import pycolmap (see oetr.cli).
import cv2
import numpy as np

from oetr.boxes import scale_ratio

SUPERGLUE = "superglue"
OETR_ASSETS = "oetr-assets"
FIELD_COUNTS = {38: SUPERGLUE, 44: OETR_ASSETS}
FORMAT_FIELDS = {
    SUPERGLUE: "name0 name1 rot0 rot1 K0(9) K1(9) T_0to1(16)",
    OETR_ASSETS: "name0 name1 K0(9) K1(9) T_0to1(16) box0(4) box1(4)",
}
# A stored matrix is rounded (the SuperGlue files keep 5 decimals): this much is tolerated.
MATRIX_TOLERANCE = 1e-3

# Shard sample fields (datagen/schema.py).
SHARD_IMAGE_FIELDS = ("image0.jpg", "image1.jpg")
SHARD_META_FIELD = "meta.json"
SHARD_META_KEYS = ("key", "size0", "size1", "K0", "K1", "T_0to1", "box0", "box1")

UNREADABLE_IMAGE = "unreadable-image"
BAD_SAMPLE = "bad-sample"
UNREADABLE_SHARD = "unreadable-shard"


class InputError(ValueError):
    """An input that cannot be evaluated at all; the message names the file (and line)."""


@dataclass
class Pair:
    """One evaluation pair with its images decoded.

    Attributes:
        key: identifier, no dots or path separators (it names files).
        name0, name1: the images as the input names them.
        image0, image1: ``(H, W, 3)`` uint8 RGB, as matched (turned, for a SuperGlue rotation).
        K0, K1: ``(3, 3)`` intrinsics of these images; T_0to1: ``(4, 4)`` camera 0 -> camera 1.
        box0, box1: ``(4,)`` ground-truth overlap boxes (xyxy, image pixels), or ``None``.
    """

    key: str
    name0: str
    name1: str
    image0: np.ndarray
    image1: np.ndarray
    K0: np.ndarray
    K1: np.ndarray
    T_0to1: np.ndarray
    box0: np.ndarray | None = None
    box1: np.ndarray | None = None

    @property
    def scale_ratio(self) -> float | None:
        """Paper Eq. 5 on the ground-truth boxes (the scale-ratio strata), ``None`` without boxes."""
        if self.box0 is None or self.box1 is None:
            return None
        return float(scale_ratio(self.box0, self.box1))


@dataclass(frozen=True)
class Skipped:
    """A pair (or a shard) that could not be evaluated: ``reason`` is a short key, ``message`` says why."""

    key: str
    reason: str
    message: str


@dataclass
class PairInput:
    """An opened input.

    Attributes:
        description: what was read (for the report).
        pairs: the stream of pairs, read lazily and once.
        total: the number of pairs the input holds, when known before reading it.
        has_boxes: whether its pairs carry ground-truth boxes.
    """

    description: str
    pairs: Iterable[Pair | Skipped]
    total: int | None
    has_boxes: bool


def decode_image(data: bytes | np.ndarray) -> np.ndarray | None:
    """Encoded image bytes -> ``(H, W, 3)`` uint8 RGB, ``None`` when not decodable. EXIF orientation is
    ignored: intrinsics and boxes refer to the stored pixel grid."""
    buffer = np.frombuffer(data, np.uint8) if isinstance(data, bytes) else data
    image = cv2.imdecode(buffer, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION) if buffer.size else None
    return None if image is None else np.ascontiguousarray(image[..., ::-1])


# --- Pairs files ----------------------------------------------------------------------------------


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
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read the pairs file ({getattr(e, 'strerror', None) or e})") from e
    fmt, lines = None, []
    for number, raw in enumerate(text.splitlines(), 1):
        fields = raw.split()
        if not fields or fields[0].startswith("#"):
            continue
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
    for name, K in (("K0", K0), ("K1", K1)):
        if not (np.allclose(K[2], [0, 0, 1], atol=MATRIX_TOLERANCE) and K[0, 0] > 0 and K[1, 1] > 0):
            raise InputError(f"{where}: {name} is not a camera matrix (last row 0 0 1, positive focal lengths)")
    R = T[:3, :3]
    if not (np.allclose(T[3], [0, 0, 0, 1], atol=MATRIX_TOLERANCE) and np.allclose(R.T @ R, np.eye(3), atol=1e-2)):
        raise InputError(f"{where}: T_0to1 is not a rigid transform (rotation, translation, last row 0 0 0 1)")
    boxes = (None, None)
    if fmt == OETR_ASSETS:
        boxes = values[34:38], values[38:42]
        for name, box in zip(("box0", "box1"), boxes, strict=True):
            if not (box[0] < box[2] and box[1] < box[3]):
                raise InputError(f"{where}: {name} {box.tolist()} is not a non-empty x0 y0 x1 y1 box")
    return PairLine(number, name0, name1, *rotations, K0, K1, T, *boxes)


def pair_key(name0: str, name1: str) -> str:
    """``<stem0>_<stem1>`` with anything but letters, digits, ``-`` and ``_`` replaced by ``-``."""
    return re.sub(r"[^A-Za-z0-9_-]", "-", f"{Path(name0).stem}_{Path(name1).stem}")


def _quarter_turn_matrices(turns: int, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """``np.rot90(image, turns)`` of a ``width x height`` image as ``(A, Q)``: ``A`` (3x3) maps pixels
    (homogeneous, COLMAP convention) of the image to the turned one; ``Q`` (3x3) is the same turn of
    camera coordinates about the optical axis."""
    A = {
        0: [[1, 0, 0], [0, 1, 0]],
        1: [[0, 1, 0], [-1, 0, width]],  # (x, y) -> (y, W - x)
        2: [[-1, 0, width], [0, -1, height]],  # (x, y) -> (W - x, H - y)
        3: [[0, -1, height], [1, 0, 0]],  # (x, y) -> (H - y, x)
    }[turns % 4]
    A = np.array([*A, [0, 0, 1]], np.float64)
    Q = np.eye(3)
    Q[:2, :2] = A[:2, :2]
    return A, Q


def rotate_view(image: np.ndarray, K: np.ndarray, turns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Turn an image ``turns`` quarter turns counter-clockwise (``np.rot90``) with its camera.

    Returns the turned ``(H', W', 3)`` image, its ``(3, 3)`` intrinsics ``A K Q^T`` (upper triangular
    again) and the ``(4, 4)`` transform from the old camera frame to the turned one (``Q``): pixel
    ``p`` of the image is pixel ``A p`` of the turned image, and ``K' Q x = A K x`` for camera points ``x``.
    """
    A, Q = _quarter_turn_matrices(turns, image.shape[1], image.shape[0])
    turn = np.eye(4)
    turn[:3, :3] = Q
    return np.ascontiguousarray(np.rot90(image, turns % 4)), A @ K @ Q.T, turn


def _unique_keys(lines: list[PairLine]) -> list[str]:
    keys, seen = [], set()
    for line in lines:
        key = pair_key(line.name0, line.name1)
        if key in seen:
            key = f"{key}_L{line.line}"
        seen.add(key)
        keys.append(key)
    return keys


def open_pairs_file(pairs: str | Path, images: str | Path) -> PairInput:
    """A pairs file (either format) over the images under ``images``.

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
            loaded = []
            for name in (line.name0, line.name1):
                try:
                    image = decode_image(np.fromfile(images / name, np.uint8))
                except OSError:
                    image = None
                loaded.append(image)
            bad = [n for n, im in zip((line.name0, line.name1), loaded, strict=True) if im is None]
            if bad:
                yield Skipped(key, UNREADABLE_IMAGE, f"{images / bad[0]}: not a decodable image")
                continue
            (image0, K0, turn0), (image1, K1, turn1) = (
                rotate_view(loaded[0], line.K0, line.rotation0),
                rotate_view(loaded[1], line.K1, line.rotation1),
            )
            T_0to1 = turn1 @ line.T_0to1 @ turn0.T  # turn0 is a rotation: its inverse is its transpose
            yield Pair(key, line.name0, line.name1, image0, image1, K0, K1, T_0to1, line.box0, line.box1)

    count = f"{len(lines)} pair" + ("s" if len(lines) != 1 else "")
    description = f"{pairs} ({fmt} format, {count}, images in {images})"
    return PairInput(description, read(), len(lines), has_boxes=fmt == OETR_ASSETS)


# --- Shards ----------------------------------------------------------------------------------------


def shard_urls(spec: str | Path, split: str = "val") -> tuple[list[str], int | None]:
    """The shards of ``spec`` and their pair count (when a manifest gives it).

    ``spec`` is a datagen build folder (its manifest's ``split`` shards), one ``.tar`` file, a glob
    (``shards/val/*.tar``) or a brace pattern (``val/scene-{000000..000003}.tar``); local files only.

    Raises:
        InputError: a folder that is not a build, a split it does not have, no matching or missing shards.
    """
    import webdataset as wds  # here: it takes a second to import, and only shard inputs need it

    path = Path(spec)
    if path.is_dir():
        manifest_path = path / "manifest.json"
        if not manifest_path.is_file():
            raise InputError(f"{path}: not a datagen build folder (no manifest.json); give it or a shard pattern")
        not_manifest = f"{manifest_path}: not a datagen manifest"
        try:
            splits = json.loads(manifest_path.read_text())["splits"]
            if not isinstance(splits, dict):
                raise TypeError("'splits' is not an object")
        except (ValueError, KeyError, TypeError) as e:
            raise InputError(f"{not_manifest} ({type(e).__name__}: {e})") from e
        if split not in splits:
            raise InputError(f"{manifest_path}: no {split!r} split (it has: {', '.join(sorted(splits)) or 'none'})")
        try:  # a split's entry: {"shards": [paths relative to the folder], "pairs": count}
            urls, total = [str(path / shard) for shard in splits[split]["shards"]], splits[split].get("pairs")
        except (KeyError, TypeError, AttributeError) as e:
            raise InputError(f"{not_manifest} ({split!r} split: {type(e).__name__}: {e})") from e
    elif "{" in str(spec):
        urls, total = list(wds.shardlists.expand_urls(str(spec))), None
    else:
        urls, total = sorted(glob.glob(str(spec))), None
        if not urls:
            raise InputError(f"{spec}: no shard file or build folder matches")
    missing = [u for u in urls if not Path(u).is_file()]
    if missing:
        raise InputError(f"{missing[0]}: no such shard file ({len(missing)} of {len(urls)} missing)")
    if not urls:
        raise InputError(f"{spec}: the {split!r} split has no shards")
    return urls, total


def decode_shard_sample(sample: dict) -> Pair | Skipped:
    """A raw webdataset sample (field name -> bytes) -> :class:`Pair`, or :class:`Skipped` (:data:`BAD_SAMPLE`)."""
    key = str(sample.get("__key__", "?"))
    try:
        meta = json.loads(sample[SHARD_META_FIELD])
        missing = [k for k in SHARD_META_KEYS if k not in meta]
        if missing:
            return Skipped(key, BAD_SAMPLE, f"sample {key}: meta.json lacks {', '.join(missing)}")
        K0, K1 = np.array(meta["K0"], np.float64), np.array(meta["K1"], np.float64)
        T_0to1 = np.array(meta["T_0to1"], np.float64)
        box0, box1 = np.array(meta["box0"], np.float64), np.array(meta["box1"], np.float64)
        sizes = [list(meta[name]) for name in ("size0", "size1")]  # [W, H] each
    except (KeyError, ValueError, TypeError) as e:
        return Skipped(key, BAD_SAMPLE, f"sample {key}: bad meta.json ({type(e).__name__}: {e})")
    if (K0.shape, K1.shape, T_0to1.shape, box0.shape, box1.shape) != ((3, 3), (3, 3), (4, 4), (4,), (4,)):
        return Skipped(key, BAD_SAMPLE, f"sample {key}: meta.json K0/K1/T_0to1/box0/box1 have wrong shapes")
    images = []
    for field, size in zip(SHARD_IMAGE_FIELDS, sizes, strict=True):
        image = decode_image(sample[field]) if sample.get(field) else None
        if image is None or [image.shape[1], image.shape[0]] != size:
            return Skipped(meta["key"], BAD_SAMPLE, f"sample {key}: {field} is missing, undecodable or not {size}")
        images.append(image)
    name0, name1 = str(meta.get("image0", "image0")), str(meta.get("image1", "image1"))
    return Pair(str(meta["key"]), name0, name1, images[0], images[1], K0, K1, T_0to1, box0, box1)


def open_shards(spec: str | Path, split: str = "val") -> PairInput:
    """The pairs of datagen shards (see :func:`shard_urls` for ``spec``), in shard order.

    A shard that breaks while being read ends with a :class:`Skipped` (:data:`UNREADABLE_SHARD`,
    keyed by the shard) after the samples read before the break; a bad sample is skipped alone.
    """
    import webdataset as wds

    urls, total = shard_urls(spec, split)

    def read() -> Iterator[Pair | Skipped]:
        for url in urls:
            try:
                for sample in wds.tarfile_to_samples()([{"url": url}]):
                    yield decode_shard_sample(sample)
            except Exception as e:  # tar, gzip and I/O errors alike mean "this shard is broken here"
                yield Skipped(Path(url).name, UNREADABLE_SHARD, f"{url}: unreadable shard ({type(e).__name__}: {e})")

    where = f"{spec} ({split} split)" if Path(spec).is_dir() else str(spec)
    return PairInput(f"{where}: {len(urls)} shard(s)", read(), total, has_boxes=True)
