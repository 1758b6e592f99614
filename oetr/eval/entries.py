"""Folders of cache entries: ``.npz`` files (no pickles) named by a digest of their identity, checked on
reading, written atomically, with counted hits, misses, unusable entries and entries a disk did not take.

The identity of an entry is a JSON object of everything its content depends on; its SHA-256 names the file
and the identity itself is stored inside and compared on loading, so an entry is used only for exactly the
inputs it was made from. What each kind of entry holds and how it is checked is its cache's business
(:mod:`oetr.eval.cache` for matches, :mod:`oetr.eval.pose_cache` for pose estimates).
"""

from __future__ import annotations

import hashlib
import json
import logging
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import numpy as np

from oetr.data.record_checks import file_stem
from oetr.utils.files import os_error_line, replace_atomically

log = logging.getLogger(__name__)
T = TypeVar("T")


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
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, EOFError, ValueError, zipfile.BadZipFile) as e:  # truncated, empty, not a zip
        raise InvalidEntryError(f"unreadable: {type(e).__name__}: {e}") from e
    if "identity" not in arrays or str(arrays["identity"]) != identity:
        raise InvalidEntryError("made from other inputs than its name says")
    return arrays
