"""Writing output files so that a full disk, a read-only folder or an interrupt never leaves half a file.

:func:`replace_atomically` writes into ``.<name>.<pid>.partial`` beside the final file and moves it into place
only once complete, removing it on any failure; its errors name the final file. :func:`os_error_line` turns an
``OSError`` into the one line a command prints.
"""

from __future__ import annotations

import errno
import hashlib
import os
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO


def replace_atomically(path: str | Path, write: Callable[[BinaryIO], None]) -> None:
    """Call ``write(file)`` on a new binary file beside ``path``, then rename it to ``path`` (replacing it).

    Readers see the previous file or the complete new one, never a part. On any error the partial file is
    removed and the previous file is untouched.

    Raises:
        OSError: the file could not be written (full disk, read-only folder, ...), with ``path`` as its
            ``filename`` when the system gave none (a ``write()`` on a full disk names no file).
    """
    path = Path(path)
    partial = path.with_name(f".{path.name}.{os.getpid()}.partial")  # hidden: a killed writer's is no output
    try:
        with open(partial, "wb") as f:
            write(f)
        os.replace(partial, path)
    except OSError as e:
        if e.filename is None or Path(e.filename) == partial:
            raise OSError(e.errno, e.strerror or str(e), str(path)) from e
        raise
    finally:
        partial.unlink(missing_ok=True)


def write_text_atomically(path: str | Path, text: str) -> None:
    """:func:`replace_atomically` for a UTF-8 text file."""
    replace_atomically(path, lambda f: f.write(text.encode()))


def file_digest(path: str | Path) -> dict:
    """``{"bytes": size, "sha256": hex digest}`` of a file: what a manifest records to tell its file from another
    run's."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            digest.update(chunk)
    return {"bytes": Path(path).stat().st_size, "sha256": digest.hexdigest()}


def os_error_line(error: OSError) -> str:
    """``"<path>: <what the system said> (<errno name>)"``, e.g. ``"out/x.h5: No space left on device (ENOSPC)"``,
    followed by ``"; nothing in <folder> was changed"`` for an error that says so (an ``unchanged`` folder)."""
    name = errno.errorcode.get(error.errno) if error.errno is not None else None
    text = f"{error.strerror or error}{f' ({name})' if name else ''}"
    if (unchanged := getattr(error, "unchanged", None)) is not None:  # oetr.utils.output_set.UnchangedOutputError
        text += f"; nothing in {unchanged} was changed"
    paths = [p for p in (error.filename, error.filename2) if p is not None]
    return f"{' -> '.join(map(str, paths))}: {text}" if paths else text
