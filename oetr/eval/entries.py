"""Folders of cache entries: ``.npz`` files (no pickles) named by a digest of their identity, checked on
reading, written atomically, with counted hits, misses, unusable entries and entries a disk did not take.

The identity of an entry is a JSON object of everything its content depends on; its SHA-256 names the file
and the identity itself is stored inside and compared on loading, so an entry is used only for exactly the
inputs it was made from. What each kind of entry holds and how it is checked is its cache's business
(:mod:`oetr.eval.cache` for matches, :mod:`oetr.eval.pose_cache` for pose estimates), with the helpers here
(:func:`checked_array`, :func:`checked_text`, :func:`check_finite`) that check an array's dtype and shape
before anything reads its values.

Entry files are untrusted: any failure to decode one (not a zip, a damaged central directory, an unknown
compression method, damaged compressed data, a bad CRC, a member that is not exactly one ``.npy`` array) makes
it an *unusable* entry, logged with its file and counted, never an exception out of :meth:`EntryFolder.load_entry`.
Every member is read whole, so that zipfile checks its CRC: ``np.load`` reads a member only as far as its
``.npy`` header says, and a damaged header that asks for less would pass unnoticed.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import math
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import numpy as np

from oetr.data.record_checks import file_stem
from oetr.utils.files import os_error_line, replace_atomically

log = logging.getLogger(__name__)
T = TypeVar("T")
# Bytes one member may declare: entries hold megabytes at most, and a bigger size is damage or a zip bomb,
# refused before anything is inflated.
MAX_MEMBER_BYTES = 1 << 30
_NPY_HEADERS = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}


class InvalidEntryError(ValueError):
    """A cache entry that cannot be used (the message says why)."""


class EntryFolder:
    """Entries in ``folder``; with ``overwrite``, every entry asked for is recomputed and rewritten.

    :attr:`hits` and :attr:`misses` count the lookups of this object; :attr:`invalid` the misses that found
    an unusable entry (logged with its file); :attr:`unwritten` the entries a full or read-only folder did
    not take (logged once for all the folders sharing ``warned``).
    """

    what = "cache entry"  # how log lines name an entry

    def __init__(self, folder: str | Path, overwrite: bool = False, warned: set[str] | None = None):
        """``warned``: the warnings already logged, shared by the folders of one cache (one line per cause)."""
        self.folder = Path(folder)
        self.overwrite = overwrite
        self.warned = set() if warned is None else warned
        self.hits = 0
        self.misses = 0
        self.invalid = 0
        self.unwritten = 0

    def counts(self) -> dict[str, int]:
        """``{"hits", "misses", "invalid", "unwritten"}``, for a report."""
        return {"hits": self.hits, "misses": self.misses, "invalid": self.invalid, "unwritten": self.unwritten}

    def entry_path(self, name: str, identity: dict, subfolder: str | None = None) -> Path:
        """``<folder>[/<subfolder>]/<name>-<digest of identity>.npz`` (names made safe for a file system)."""
        digest = hashlib.sha256(_text(identity).encode()).hexdigest()[:20]
        folder = self.folder if subfolder is None else self.folder / file_stem(subfolder)
        return folder / f"{file_stem(name)}-{digest}.npz"

    def load_entry(self, path: Path, identity: dict, parse: Callable[[dict[str, np.ndarray]], T]) -> T | None:
        """``parse`` of the arrays at ``path`` (it raises :class:`InvalidEntryError` for arrays it cannot use);
        ``None`` when absent, unusable (logged and counted), or when overwriting."""
        entry = None
        if not self.overwrite and path.is_file():
            try:
                entry = parse(_read_arrays(path, _text(identity)))
            except InvalidEntryError as e:
                self.invalid += 1
                log.warning("%s: unusable %s (%s); computed again", path, self.what, e)
        if entry is None:
            self.misses += 1
        else:
            self.hits += 1
        return entry

    def store_entry(self, path: Path, identity: dict, arrays: dict[str, np.ndarray]) -> None:
        """Write ``arrays`` and the identity at ``path`` (atomically: a half-written file is never read). A folder
        that cannot be written (read-only, full) is logged once and counted (:attr:`unwritten`), not an error."""
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            replace_atomically(path, lambda f: np.savez(f, identity=np.array(_text(identity)), **arrays))
        except OSError as e:  # the results are right; only the next run pays for the missing entry
            self.unwritten += 1
            if "unwritten" not in self.warned:
                self.warned.add("unwritten")
                log.warning("%s; cache entries are not written (counted in report.json)", os_error_line(e))


def _text(identity: dict) -> str:
    return json.dumps(identity, sort_keys=True)


def _read_arrays(path: Path, identity: str) -> dict[str, np.ndarray]:
    """The arrays at ``path``, which must have been made from ``identity`` (its file name holds the identity's
    digest, so another identity there is a damaged or forged file)."""
    try:
        arrays = _decoded(path)
    except Exception as e:  # zipfile, zlib, bz2, lzma and numpy raise many kinds on damaged bytes: all unusable
        raise InvalidEntryError(f"unreadable: {type(e).__name__}: {e}") from e
    if checked_text(arrays, "identity") != identity:
        raise InvalidEntryError("made from other inputs than its name says")
    return arrays


def _decoded(path: Path) -> dict[str, np.ndarray]:
    """``{name: array}`` of every ``<name>.npy`` member of the zip at ``path`` (what ``np.savez`` writes)."""
    with zipfile.ZipFile(path) as archive:
        return {_array_name(info): _member_array(archive, info) for info in archive.infolist()}


def _array_name(info: zipfile.ZipInfo) -> str:
    if not info.filename.endswith(".npy"):
        raise ValueError(f"member {info.filename!r:.60} is not an array")
    return info.filename.removesuffix(".npy")


def _member_array(archive: zipfile.ZipFile, info: zipfile.ZipInfo) -> np.ndarray:
    """The array of one member, its bytes read whole: zipfile checks the CRC once it reaches the end."""
    if info.file_size > MAX_MEMBER_BYTES:
        raise ValueError(f"{info.filename}: {info.file_size} bytes, more than an entry holds")
    data = archive.read(info)
    try:
        return _npy_array(data)
    except ValueError as e:  # numpy's words do not name the member
        raise ValueError(f"{info.filename}: {e}") from e


def _npy_array(data: bytes) -> np.ndarray:
    """The array of one ``.npy`` file's bytes, which must be exactly its header and the data the header
    announces (no pickled objects); checked before allocating, so a damaged shape allocates nothing."""
    stream = io.BytesIO(data)
    version = np.lib.format.read_magic(stream)
    if version not in _NPY_HEADERS:
        raise ValueError(f".npy version {version}")
    shape, fortran_order, dtype = _NPY_HEADERS[version](stream)
    if dtype.hasobject:
        raise ValueError(f"{dtype} holds Python objects")
    count, offset = math.prod(shape), stream.tell()
    if count * dtype.itemsize != len(data) - offset:
        raise ValueError(f"{len(data) - offset} bytes of data for a {dtype} array of shape {shape}")
    flat = np.frombuffer(data, dtype, count, offset)
    return flat.reshape(shape, order="F" if fortran_order else "C").copy()  # writable, as np.load's


def checked_array(arrays: dict[str, np.ndarray], name: str, dtype: type, shape: tuple[int | None, ...]) -> np.ndarray:
    """``arrays[name]``, which must be of exactly ``dtype`` (what the cache writes) and ``shape`` (``None``:
    any length on that axis); raises :class:`InvalidEntryError` naming the array otherwise. Check this
    before any value: ``np.isfinite`` of text raises ``TypeError``."""
    if name not in arrays:
        raise InvalidEntryError(f"no {name!r} array")
    array, dtype = arrays[name], np.dtype(dtype)
    fits = len(array.shape) == len(shape) and all(w is None or n == w for n, w in zip(array.shape, shape, strict=True))
    if array.dtype != dtype or not fits:
        wanted = "(" + ", ".join("N" if w is None else str(w) for w in shape) + ")"
        raise InvalidEntryError(f"{name}: {array.dtype} {array.shape}, not {dtype} {wanted}")
    return array


def checked_text(arrays: dict[str, np.ndarray], name: str) -> str:
    """The text of ``arrays[name]``, which must be one string (a 0-d unicode array, as ``np.array(str)``)."""
    if name not in arrays:
        raise InvalidEntryError(f"no {name!r} array")
    array = arrays[name]
    if array.dtype.kind != "U" or array.shape != ():
        raise InvalidEntryError(f"{name}: {array.dtype} {array.shape}, not one string")
    return str(array)


def check_finite(name: str, array: np.ndarray) -> None:
    """Raise :class:`InvalidEntryError` unless every value of the (checked, numeric) ``array`` is finite."""
    if not np.isfinite(array).all():
        raise InvalidEntryError(f"{name}: not finite")
