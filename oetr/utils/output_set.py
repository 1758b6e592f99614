"""A command's outputs as one commit: all of them replaced together, or none.

Every output is first written whole into a staging folder, ``OUT/.staging/``, beside the outputs it replaces.
:meth:`OutputSet.commit` then writes the list of names (``OUT/.staging/COMMIT``, atomically), moves each staged
file or folder into place (a rename within one file system: no byte is written, so a full disk cannot stop it
half way), removes the outputs the run no longer makes, and removes the staging folder. Until the list exists, a
failed or killed run has changed nothing in ``OUT``: the earlier outputs are whole. A run killed after it, in
the middle of the renames, had finished every output; the next :class:`OutputSet` on the folder finishes them
(rolls forward) before it starts. Nothing is deleted before its replacement is complete.

All of it happens under :class:`~oetr.utils.folder_lock.FolderLock` (``OUT/.lock``): two runs into one folder
never mix their outputs, and the second is refused at once.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable, Iterable
from pathlib import Path

from oetr.utils.files import write_text_atomically
from oetr.utils.folder_lock import FolderLock
from oetr.utils.signals import raise_if_interrupted

STAGING = ".staging"
COMMIT = "COMMIT"  # in the staging folder: the outputs to move into place and those to remove
REPLACED = ".replaced"  # in the staging folder: the earlier folders moved aside, removed with it


class UnchangedOutputError(OSError):
    """An output could not be written; nothing of ``folder`` was changed (:func:`oetr.utils.files.os_error_line`
    says so)."""

    def __init__(self, error: OSError, path: Path, folder: Path):
        super().__init__(error.errno, error.strerror or str(error), str(path))
        self.unchanged = folder


class OutputSet:
    """``with OutputSet(out) as outputs:`` write ``outputs.staged(name)``, then ``outputs.commit([...])``.

    Leaving the block without a commit (an error, an interrupt) removes what was staged and leaves ``out`` as
    it was. ``out`` is created if missing.

    Raises (on entry):
        FolderBusyError: another run holds ``out``.
        OSError: ``out`` cannot be created or written, naming it.
    """

    def __init__(self, out: str | Path, lock: FolderLock | None = None):
        self.out = Path(out)
        self.staging = self.out / STAGING
        self.lock = lock or FolderLock(self.out)
        self.committed = False

    def __enter__(self) -> OutputSet:
        self.out.mkdir(parents=True, exist_ok=True)
        self.lock.__enter__()
        try:
            self._settle()
            self.staging.mkdir()
        except BaseException:
            self.lock.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if not self.committed:
                shutil.rmtree(self.staging, ignore_errors=True)
        finally:
            self.lock.__exit__(exc_type, exc, tb)

    def staged(self, name: str) -> Path:
        """Where the output ``name`` (a file or a folder, relative to ``out``) is written before the commit."""
        return self.staging / name

    def write(self, name: str, write: Callable[[Path], None]) -> None:
        """``write(path)`` the output ``name`` at its staged path.

        Raises:
            UnchangedOutputError: ``write`` failed with an ``OSError`` (a full disk, a file size limit); it names
                the final output, and says that nothing in ``out`` was changed.
        """
        try:
            write(self.staged(name))
        except OSError as e:
            raise UnchangedOutputError(e, self.out / name, self.out) from e

    def commit(self, names: Iterable[str], remove: Iterable[str] = ()) -> None:
        """Move the staged outputs ``names`` into place and remove the earlier outputs ``remove`` (those this
        run does not make, so that none is left beside outputs of another run).

        Raises:
            FileNotFoundError: an output of ``names`` was not staged (nothing in ``out`` has changed then).
            KeyboardInterrupt: a signal was received and swallowed (:func:`oetr.utils.signals.raise_if_interrupted`).
        """
        raise_if_interrupted()  # a Ctrl-C that a finalizer swallowed still leaves ``out`` as it was
        names, remove = list(names), [r for r in remove if r not in names]
        if missing := [n for n in names if not self.staged(n).exists()]:
            raise FileNotFoundError(f"{self.staged(missing[0])}: an output to commit was never written")
        write_text_atomically(self.staging / COMMIT, json.dumps({"outputs": names, "remove": remove}) + "\n")
        self._move_in(names, remove)
        self.committed = True

    def _move_in(self, names: list[str], remove: list[str]) -> None:
        replaced = self.staging / REPLACED
        replaced.mkdir(exist_ok=True)
        for index, name in enumerate([*names, *remove]):
            final, staged = self.out / name, self.staged(name)
            if name in names and not staged.exists():
                continue  # moved in by the run this one rolls forward
            if final.is_dir() and not final.is_symlink():
                final.rename(replaced / str(index))  # a folder cannot be replaced by a rename onto it
            elif name in remove:
                final.unlink(missing_ok=True)
            if name in names:
                staged.rename(final)
        shutil.rmtree(self.staging)

    def _settle(self) -> None:
        """Finish the commit of a run killed during its renames, or remove what a failed run staged."""
        if not self.staging.exists():
            return
        commit = self.staging / COMMIT
        try:
            listed = json.loads(commit.read_text())
            names, remove = list(map(str, listed["outputs"])), list(map(str, listed["remove"]))
        except (OSError, ValueError, KeyError, TypeError):  # no list: that run changed nothing in OUT
            names = remove = None
        if names is None or not all(map(_plain_name, [*names, *remove])):
            shutil.rmtree(self.staging)
            return
        self._move_in(names, remove)


def _plain_name(name: str) -> bool:
    """An output name of ``OUT`` itself: one path part, neither ``.`` nor ``..`` (a list from a file is checked)."""
    return bool(name) and "/" not in name and name not in (".", "..")
