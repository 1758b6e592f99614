"""One build at a time per output folder: :class:`oetr.utils.folder_lock.FolderLock` (an exclusive ``flock`` on
``OUT/.lock``, held for the whole build, gone with its last holder), refusing a second build with a
:class:`~datagen.errors.BadInputError`."""

from __future__ import annotations

from pathlib import Path

from datagen.errors import BadInputError
from oetr.utils.folder_lock import LOCK_NAME, FolderLock

__all__ = ["LOCK_NAME", "BuildLock", "FolderBusyError"]


class FolderBusyError(BadInputError):
    """Another build holds the output folder; ``holder`` says which (pid, host, since when)."""

    def __init__(self, path: str | Path, holder: str):
        super().__init__(path, f"is being built by {holder}", "busy")
        self.args = (f"{path} is being built by {holder}",)
        self.holder = holder

    def __reduce__(self):
        return type(self), (self.path, self.holder)


class BuildLock(FolderLock):
    """``with BuildLock(out): ...`` holds ``out/.lock`` or raises :class:`FolderBusyError` at once."""

    def busy_error(self, holder: str) -> Exception:
        return FolderBusyError(self.path.parent, holder)
