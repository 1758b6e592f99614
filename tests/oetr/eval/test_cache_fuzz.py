"""Fuzzing both caches of ``oetr evaluate``: real entries (written by the caches' own ``store``) damaged at random,
byte flips anywhere (in stored and in deflated files), truncations, edited fields of the zip's central directory,
and arrays replaced by others of the wrong dtype or shape, non-finite or out-of-range values, poses that are not
rotations. Reading one back always gives what was written or reports the entry invalid; nothing else escapes."""

from __future__ import annotations

import io
import struct
import zipfile

import numpy as np
import pytest
from cache_entries import MatchEntry, PoseEntry, write_match_entries, write_pose_entry
from hypothesis import given, settings
from hypothesis import strategies as st

from oetr.guidance.modes import GT, NONE

# Derandomized: the same examples every run (CI must not fail by chance); widen max_examples to search more.
FUZZ = settings(max_examples=200, deadline=None, derandomize=True, database=None)

Entry = MatchEntry | PoseEntry


class Written:
    """An entry and its file's bytes as written (every example rewrites the file)."""

    def __init__(self, entry: Entry, data: bytes):
        self.entry, self.data = entry, data

    def __iter__(self):
        return iter((self.entry, self.data))

    def __repr__(self) -> str:  # hypothesis prints the fixture with a failing example
        return f"Written({self.entry.path.parent.name}/{self.entry.path.name})"


@pytest.fixture(scope="module")
def entries(tmp_path_factory) -> list[Written]:
    """The ``none``, ``gt`` and checked ``model`` match entries and a pose entry (found and missing estimates)."""
    folder = tmp_path_factory.mktemp("fuzzed_caches")
    written = [*write_match_entries(folder / "matches").values(), write_pose_entry(folder / "poses")]
    return [Written(entry, entry.path.read_bytes()) for entry in written]


def _read_back(entry: Entry, data: bytes) -> None:
    """``data`` as the entry's file reads as the entry written, or as an invalid entry (counted)."""
    entry.path.write_bytes(data)
    cache = entry.cache()
    value = entry.load(cache)
    if value is None:
        assert (cache.invalid, cache.misses) == (1, 1)
    else:
        assert entry.same(value) and cache.hits == 1


def _either(written: bytes, rng: np.random.Generator) -> bytes:
    """An entry's file as written (``np.savez``: stored members) or, half the time, its members deflated."""
    return written if rng.random() < 0.5 else _deflated(written)


def _deflated(data: bytes) -> bytes:
    out = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(data)) as source, zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as target:
        for info in source.infolist():
            target.writestr(info.filename, source.read(info))
    return out.getvalue()


def test_untouched_entries_read_back_as_written(entries):
    for entry, written in entries:
        for data in (written, _deflated(written)):
            entry.path.write_bytes(data)
            assert entry.same(entry.load(entry.cache())), entry.path


@FUZZ
@given(which=st.integers(0, 3), seed=st.integers(0, 2**32 - 1))
def test_flipped_bytes(entries, which, seed):
    entry, written = entries[which]
    rng = np.random.default_rng(seed)
    data = bytearray(_either(written, rng))
    for at in rng.integers(0, len(data), rng.integers(1, 5)):
        data[at] ^= int(rng.integers(1, 256))
    _read_back(entry, bytes(data))


@FUZZ
@given(which=st.integers(0, 3), seed=st.integers(0, 2**32 - 1))
def test_truncated(entries, which, seed):
    entry, written = entries[which]
    rng = np.random.default_rng(seed)
    data = _either(written, rng)
    _read_back(entry, data[: int(rng.integers(0, len(data)))])


# (offset, bytes) of the fields of a central directory record (PK\1\2) and of its end record (PK\5\6).
RECORD_FIELDS = [(o, 2) for o in (4, 6, 8, 10, 12, 14)] + [(o, 4) for o in (16, 20, 24)]
RECORD_FIELDS += [(o, 2) for o in (28, 30, 32, 34, 36)] + [(38, 4), (42, 4)]
END_FIELDS = [(o, 2) for o in (4, 6, 8, 10)] + [(12, 4), (16, 4), (20, 2)]


def _field_value(old: int, size: int, rng: np.random.Generator) -> int:
    top = (1 << (8 * size)) - 1
    choices = [0, top, old + 1, old - 1, old ^ (1 << int(rng.integers(8 * size))), int(rng.integers(top + 1))]
    return choices[int(rng.integers(len(choices)))] & top


@FUZZ
@given(which=st.integers(0, 3), seed=st.integers(0, 2**32 - 1))
def test_edited_central_directory(entries, which, seed):
    entry, written = entries[which]
    rng = np.random.default_rng(seed)
    data = bytearray(_either(written, rng))
    end = data.rindex(b"PK\x05\x06")
    records = [i for i in range(end) if data[i : i + 4] == b"PK\x01\x02"]
    for _ in range(rng.integers(1, 3)):
        if rng.random() < 0.8:
            base, fields = records[int(rng.integers(len(records)))], RECORD_FIELDS
        else:
            base, fields = end, END_FIELDS
        offset, size = fields[int(rng.integers(len(fields)))]
        form = "<H" if size == 2 else "<I"
        (old,) = struct.unpack_from(form, data, base + offset)
        struct.pack_into(form, data, base + offset, _field_value(old, size, rng))
    _read_back(entry, bytes(data))


def _wrong_dtype(a: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    names = ("float32", "float64", "int32", "int64", "bool", "complex128", "U4")
    # Text becomes numbers: another string dtype would still be text.
    dtypes = [d for d in map(np.dtype, names) if d != a.dtype and not d.kind == a.dtype.kind == "U"]
    dtype = dtypes[int(rng.integers(len(dtypes)))]
    return np.zeros(a.shape, dtype) if a.dtype.kind == "U" else a.astype(dtype)


def _wrong_shape(a: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    if rng.random() < 0.5:
        return a[..., None]
    return a[..., :-1] if a.ndim else a[None]


def _at_random(a: np.ndarray, value, rng: np.random.Generator) -> np.ndarray:
    """``a`` with one random element set to ``value`` (all of them, as float64, where a float does not belong)."""
    if isinstance(value, float) and a.dtype.kind != "f":
        return np.full(a.shape, value)
    b = a.copy()
    if b.size:
        b.flat[int(rng.integers(b.size))] = value
    return b


def _non_finite(a, rng):
    return _at_random(a, [np.nan, np.inf, -np.inf][int(rng.integers(3))], rng)


def _huge(a, rng):
    if a.dtype.kind == "f":
        return _at_random(a, float(rng.choice([1e300, -1e300])), rng)
    return _at_random(a, int(rng.choice([np.iinfo(a.dtype).max, np.iinfo(a.dtype).min])), rng)


def _negative(a, rng):
    return _at_random(a, -1 if a.dtype.kind in "iu" else -1.0, rng)


# Values each array is refused with (any wrong dtype, shape or non-finite value is refused in every array).
# Not here: huge scores, seconds and model boxes (no bound holds for them) and other text in ``reason``
# (free text): they are forgeries the checks cannot tell from a real entry.
HUGE = {"kpts0", "kpts1", "matches", "windows", "R", "t", "inliers"}
NEGATIVE = {"matches", "windows", "inliers", "seconds"}
TEXTS = {
    "path": ["teleported", "", "guided" * 1000],
    "verified": ["[]", '{"plain": 1}', '{"plain": {"inliers": -1, "cells": 0}}', '{"plain": {"inliers": 1}}',
                 '{"plain": {"inliers": 1.5, "cells": 2}}', '{"plain": {"inliers": true, "cells": 2}}',
                 '{"guided": {"inliers": 1, "cells": 2}}', "[" * 10_000, "NaN", "", "{"],
    "identity": ["{}", "", "null"],
}  # fmt: skip


def _not_a_pose(arrays: dict[str, np.ndarray], rng: np.random.Generator) -> dict[str, np.ndarray]:
    """A found estimate's R made no rotation or its t no unit vector, or one ``found`` flag flipped."""
    found = np.argwhere(arrays["found"])
    i, j = found[int(rng.integers(len(found)))]
    R, t, flags = arrays["R"].copy(), arrays["t"].copy(), arrays["found"].copy()
    kind = int(rng.integers(6))
    if kind == 0:
        R[i, j] = -R[i, j]  # a reflection (orthonormal, det -1)
    elif kind == 1:
        R[i, j] = R[i, j][[1, 0, 2]]  # rows swapped: det -1
    elif kind == 2:
        R[i, j] = R[i, j] * rng.choice([0.9, 1.01, 2.0])
    elif kind == 3:
        R[i, j] = rng.normal(size=(3, 3))
    elif kind == 4:
        t[i, j] = t[i, j] * rng.choice([0.0, 0.5, 2.0])
    else:
        flags.flat[int(rng.integers(flags.size))] ^= True  # found without a pose, or a pose's inliers unfound
    return {**arrays, "R": R, "t": t, "found": flags}


def _removed(a, rng) -> None:
    return None


def _replaced(entry: Entry, arrays: dict[str, np.ndarray], rng: np.random.Generator) -> dict[str, np.ndarray]:
    """The entry's ``arrays`` with one of them replaced by a value the checks must refuse, or removed."""
    if isinstance(entry, PoseEntry) and rng.random() < 0.3:
        return _not_a_pose(arrays, rng)
    name = sorted(arrays)[int(rng.integers(len(arrays)))]
    corruptions = [_wrong_dtype, _wrong_shape, _non_finite]
    if name != "reason":  # entries written before the guidance check have none
        corruptions.append(_removed)
    bounded_boxes = isinstance(entry, MatchEntry) and entry.identity["mode"] in (NONE, GT) and name.startswith("box")
    if name in HUGE or bounded_boxes:
        corruptions.append(_huge)
    if name in NEGATIVE:
        corruptions.append(_negative)
    if name in TEXTS:
        texts = TEXTS[name]
        corruptions.append(lambda a, rng: np.array(texts[int(rng.integers(len(texts)))]))
    replacement = corruptions[int(rng.integers(len(corruptions)))](arrays[name], rng)
    return {k: v for k, v in arrays.items() if k != name} | ({} if replacement is None else {name: replacement})


@FUZZ
@given(which=st.integers(0, 3), seed=st.integers(0, 2**32 - 1))
def test_replaced_arrays(entries, which, seed):
    entry, written = entries[which]
    with np.load(io.BytesIO(written)) as data:
        arrays = {k: data[k] for k in data.files}
    out = io.BytesIO()
    np.savez(out, **_replaced(entry, arrays, np.random.default_rng(seed)))
    _read_back(entry, out.getvalue())
