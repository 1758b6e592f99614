"""One writer at a time per output folder: an exclusive ``flock`` on ``OUT/.lock``, held while a command writes.

The lock belongs to the open file, so it goes away with the last process holding it (the command and any
worker it hands the file to), however they end: a killed run never leaves a stale lock. The file itself stays;
it holds the last holder's pid, host and start time, for the message a second writer gets. A second writer
does not wait: it is refused at once, before it has written anything.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import time
from pathlib import Path

LOCK_NAME = ".lock"


class FolderBusyError(ValueError):
    """Another process holds the output folder; ``holder`` says which (pid, host, since when)."""

    def __init__(self, path: str | Path, holder: str):
        super().__init__(f"{path} is being written by {holder}")
        self.path, self.holder = Path(path), holder

    def __reduce__(self):
        return type(self), (self.path, self.holder)


def _describe(holder: bytes) -> str:
    try:
        info = json.loads(holder)
        return f"pid {info['pid']} on {info['host']} (since {info['since']})"
    except (ValueError, KeyError, TypeError):  # the holder has not written its name yet
        return "another process"


class FolderLock:
    """``with FolderLock(out): ...`` holds ``out/.lock`` or raises :meth:`busy_error` at once (no waiting)."""

    def __init__(self, out: str | Path):
        self.path = Path(out) / LOCK_NAME
        self.fd: int | None = None

    def busy_error(self, holder: str) -> Exception:
        """The error a second writer gets (subclasses give their own kind)."""
        return FolderBusyError(self.path.parent, holder)

    def __enter__(self):
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _describe(os.pread(fd, 4096, 0))
            os.close(fd)
            raise self.busy_error(holder) from None
        since = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "since": since}).encode(), 0)
        self.fd = fd
        return self

    def fileno(self) -> int:
        return self.fd

    def __exit__(self, exc_type, exc, tb) -> None:
        os.close(self.fd)  # releases the lock (workers that inherited it are gone by now)
        self.fd = None
