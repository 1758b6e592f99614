"""A full disk and a read-only folder, injected as the kernel reports them (root ignores ``chmod``, and a real
full disk needs a mount): :func:`full_disk` makes the files that :func:`oetr.utils.files.replace_atomically`
opens raise ``ENOSPC`` from ``write()`` once ``limit`` bytes are written (naming no file, as ``write()`` does);
:func:`read_only` makes ``mkdir`` and those files under a folder raise ``EROFS``."""

from __future__ import annotations

import builtins
import errno
import io
import os
from pathlib import Path

import oetr.utils.files


class _FullDiskFile(io.FileIO):
    limit = 0

    def write(self, data) -> int:
        if self.tell() + len(memoryview(data)) > self.limit:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return super().write(data)


def full_disk(monkeypatch, limit: int = 0, folder: Path | None = None) -> None:
    """Every file :mod:`oetr.utils.files` writes (under ``folder`` only, when given: a disk of its own) takes
    ``limit`` bytes, then the disk is full."""

    def open_on_a_full_disk(path, mode="r", *args, **kwargs):
        if "w" not in mode or (folder is not None and not str(path).startswith(str(folder) + os.sep)):
            return builtins.open(path, mode, *args, **kwargs)
        file = _FullDiskFile(path, "w")
        file.limit = limit
        return io.BufferedWriter(file)  # what open(path, "wb") returns

    monkeypatch.setattr(oetr.utils.files, "open", open_on_a_full_disk, raising=False)


def read_only(monkeypatch, folder: Path) -> None:
    """``folder`` and everything under it can be neither created (``mkdir``) nor written by
    :mod:`oetr.utils.files` (``EROFS``)."""
    real_mkdir, folder = os.mkdir, str(folder)

    def refuse(path) -> None:
        if str(path) == folder or str(path).startswith(folder + os.sep):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))

    def mkdir(path, *args, **kwargs):
        refuse(path)
        return real_mkdir(path, *args, **kwargs)

    def open_read_only(path, mode="r", *args, **kwargs):
        if "w" in mode:
            refuse(path)
        return builtins.open(path, mode, *args, **kwargs)

    monkeypatch.setattr(os, "mkdir", mkdir)
    monkeypatch.setattr(oetr.utils.files, "open", open_read_only, raising=False)
