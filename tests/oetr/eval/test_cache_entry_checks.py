"""Match cache entries are untrusted: a damaged file (any zip or compression failure, text where numbers belong)
and a forged one with the right identity (keypoints outside what the matcher saw, windows outside the images,
arrays of other dtypes or inconsistent shapes) are logged with their file, counted invalid and computed again,
never a traceback and never used."""

from __future__ import annotations

import io
import json
import shutil
import struct
import zipfile
from dataclasses import replace

import numpy as np
import pytest
from cache_entries import MatchEntry, same_matches, write_match_entries

from oetr.guidance.modes import GT, MODEL, NONE


@pytest.fixture(scope="module")
def written(tmp_path_factory) -> dict[str, MatchEntry]:
    return write_match_entries(tmp_path_factory.mktemp("match_entries"))


@pytest.fixture
def entries(written, tmp_path) -> dict[str, MatchEntry]:
    """The written entries, copied into a cache of the test's own."""
    folder = next(iter(written.values())).folder
    shutil.copytree(folder, tmp_path, dirs_exist_ok=True)
    return {m: replace(e, folder=tmp_path, path=tmp_path / e.path.relative_to(folder)) for m, e in written.items()}


def _arrays(path) -> dict[str, np.ndarray]:
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


def _forge(file, /, **arrays) -> None:
    """Rewrite the entry with some arrays replaced: a valid zip (its CRCs right), the same identity."""
    np.savez(file, **{**_arrays(file), **arrays})


def _refused(entry: MatchEntry, caplog, reason: str) -> None:
    """The entry is logged with its file and ``reason``, counted invalid and a miss; once written again, a hit."""
    cache = entry.cache()
    assert entry.load(cache) is None
    assert (cache.invalid, cache.misses, cache.hits) == (1, 1, 0)
    assert f"{entry.path}: unusable cache entry" in caplog.text and reason in caplog.text
    cache.store(entry.identity, entry.entry)
    assert same_matches(entry.load(cache), entry.entry) and cache.hits == 1


def _central_directory(data: bytes) -> list[int]:
    """Offsets of the zip's central directory records."""
    start = data.rindex(b"PK\x05\x06")
    first = struct.unpack_from("<I", data, start + 16)[0]
    return [i for i in range(first, start) if data[i : i + 4] == b"PK\x01\x02"]


def _unknown_method(path) -> None:
    """The compression method of the first member, in the central directory, one zipfile does not know."""
    data = bytearray(path.read_bytes())
    struct.pack_into("<H", data, _central_directory(data)[0] + 10, 99)
    path.write_bytes(bytes(data))


def _deflated(path) -> bytes:
    """The entry's members deflated (a valid zip, as ``np.savez_compressed`` writes)."""
    out = io.BytesIO()
    with zipfile.ZipFile(path) as source, zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as target:
        for info in source.infolist():
            target.writestr(info.filename, source.read(info))
    return out.getvalue()


def _damaged_deflate(path) -> None:
    """The first member's deflated data starts with a block of the reserved type: ``zlib.error``."""
    data = bytearray(_deflated(path))
    names, extra = struct.unpack_from("<HH", data, 26)
    data[30 + names + extra] = 0xFF
    path.write_bytes(bytes(data))


def _not_an_array(path) -> None:
    """A member that is not a ``.npy`` file, CRC right (``np.load`` returns its bytes instead of an array)."""
    out = io.BytesIO()
    with zipfile.ZipFile(path) as source, zipfile.ZipFile(out, "w") as target:
        for info in source.infolist():
            target.writestr(info.filename, b"not an array" if info.filename == "kpts0.npy" else source.read(info))
    path.write_bytes(out.getvalue())


def _smaller_header(path) -> None:
    """``kpts0``'s ``.npy`` header asks for fewer rows than it holds (its CRC not updated: the bytes are damaged)."""
    data = bytearray(path.read_bytes())
    count = len(_arrays(path)["kpts0"])
    shape = f"'shape': ({count}, 2)".encode()
    at = data.index(shape)  # kpts0's header: the first member of that shape
    data[at : at + len(shape)] = f"'shape': ({count - 1:>{len(str(count))}}, 2)".encode()  # as long
    path.write_bytes(bytes(data))


DAMAGE = {
    "unknown compression method": (_unknown_method, "NotImplementedError"),
    "damaged deflated data": (_damaged_deflate, "error: Error -3 while decompressing"),
    "member not an array": (_not_an_array, "the magic string is not correct"),
    "header shape changed": (_smaller_header, "Bad CRC-32"),
    "boxes of text": (lambda p: _forge(p, box0=np.array(["1", "2", "3", "4"])), "box0: <U1 (4,), not float64"),
    "seconds of text": (lambda p: _forge(p, seconds=np.array("0.5")), "seconds: <U3 (), not float64"),
    "windows of text": (lambda p: _forge(p, windows=np.full((2, 6), "9")), "windows: <U1 (2, 6), not int64"),
}


@pytest.mark.parametrize("damage", list(DAMAGE))
def test_a_damaged_entry_is_logged_counted_and_made_again(entries, caplog, damage):
    corrupt, reason = DAMAGE[damage]
    entry = entries[GT]
    corrupt(entry.path)
    _refused(entry, caplog, reason)


def test_a_deflated_entry_is_read_as_it_was_written(entries):
    entry = entries[MODEL]
    entry.path.write_bytes(_deflated(entry.path))
    cache = entry.cache()
    assert same_matches(entry.load(cache), entry.entry) and cache.hits == 1


def _moved(entry: MatchEntry, name: str, x: float) -> np.ndarray:
    """The entry's keypoints ``name``, the first one moved to ``x``."""
    points = _arrays(entry.path)[name].copy()
    points[0, 0] = x
    return points


def _window(entry: MatchEntry, k: int, **fields) -> np.ndarray:
    windows = _arrays(entry.path)["windows"].copy()
    for field, value in fields.items():
        windows[k, ["x0", "y0", "width", "height", "out_width", "out_height"].index(field)] = value
    return windows


def _counts(**verified) -> np.ndarray:
    return np.array(json.dumps(verified))


# Forged arrays of a right identity: (mode of the entry, arrays it is rewritten with, what the log says).
FORGERIES = {
    # The gt entry's window of image 0 is its crop [40, 120) x [53, 113), image 1 is 160 x 120.
    "keypoint left of its crop": (GT, lambda e: {"kpts0": _moved(e, "kpts0", 30.0)}, "kpts0: keypoints outside"),
    "keypoint right of its image": (NONE, lambda e: {"kpts1": _moved(e, "kpts1", 170.0)}, "kpts1: keypoints out"),
    "window past its image": (GT, lambda e: {"windows": _window(e, 0, width=130)}, "reaches past its 160x160 image"),
    "window beyond the long side": (GT, lambda e: {"windows": _window(e, 0, out_width=129)}, "beyond the long side"),
    "plain path on a crop": (NONE, lambda e: {"windows": _window(e, 0, x0=10, width=150)}, "not the whole image"),
    "plain windows of other sizes": (NONE, lambda e: {"windows": _window(e, 1, height=100)}, "not the whole image"),
    "negative match index": (NONE, lambda e: {"matches": -_arrays(e.path)["matches"]}, "indices out of range"),
    "one score too many": (GT, lambda e: {"scores": np.append(_arrays(e.path)["scores"], 1.0)}, "scores: float64"),
    "keypoints of float32": (GT, lambda e: {"kpts1": _arrays(e.path)["kpts1"].astype(np.float32)}, "kpts1: float32"),
    "matches of int32": (GT, lambda e: {"matches": _arrays(e.path)["matches"].astype(np.int32)}, "matches: int32"),
    "three coordinates": (GT, lambda e: {"kpts0": np.zeros((3, 3))}, "kpts0: float64 (3, 3), not float64 (N, 2)"),
    "unknown path": (GT, lambda e: {"path": np.array("teleported")}, "path: 'teleported', not a matching path"),
    "guided path in the none mode": (NONE, lambda e: {"path": np.array("guided")}, "not a matching path of the none"),
    "path of numbers": (GT, lambda e: {"path": np.array(1.0)}, "path: float64 (), not one string"),
    "negative verified count": (MODEL, lambda e: {"verified": _counts(plain={"inliers": -1, "cells": 0})}, "verified"),
    "verified without plain": (MODEL, lambda e: {"verified": _counts(guided={"inliers": 1, "cells": 1})}, "verified"),
    "verified a bool": (MODEL, lambda e: {"verified": _counts(plain={"inliers": True, "cells": 1})}, "verified"),
    "deeply nested verified": (MODEL, lambda e: {"verified": np.array("[" * 100_000)}, "verified: not JSON"),
    "no counts of a check": (MODEL, lambda e: {"verified": np.array("null")}, "not the plain (and guided) counts"),
    "counts without a check": (GT, lambda e: {"verified": _counts(plain={"inliers": 1, "cells": 1})}, "without a"),
    "unchecked path of a check": (MODEL, lambda e: {"path": np.array("plain")}, "not a matching path of the model"),
    "other ground-truth boxes": (GT, lambda e: {"box0": np.array([0.0, 0, 80, 60])}, "not the pair's ground-truth"),
    "boxes in the none mode": (NONE, lambda e: {"box1": np.array([0.0, 0, 80, 60])}, "none mode matches without"),
    "three box numbers": (MODEL, lambda e: {"box0": np.zeros(3)}, "box0: (3,), not empty or 4 numbers"),
    "negative seconds": (MODEL, lambda e: {"seconds": np.array(-1.0)}, "seconds: not a finite number >= 0"),
    "another identity": (GT, lambda e: {"identity": np.array("{}")}, "made from other inputs"),
}


@pytest.mark.parametrize("forgery", list(FORGERIES))
def test_a_forged_entry_is_refused(entries, caplog, forgery):
    mode, arrays, reason = FORGERIES[forgery]
    entry = entries[mode]
    _forge(entry.path, **arrays(entry))
    _refused(entry, caplog, reason)


def test_windows_are_checked_against_the_images_only_when_their_sizes_are_given(entries):
    """Without the pair's sizes (a caller that does not know them) a window past the image cannot be seen."""
    entry = entries[GT]
    _forge(entry.path, windows=_window(entry, 0, width=130))  # its keypoints inside still
    cache = entry.cache()
    assert cache.load(entry.identity) is not None and entry.load(cache) is None and cache.invalid == 1
