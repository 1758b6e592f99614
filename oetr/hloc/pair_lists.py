"""hloc's pairs files (``name0 name1`` a line, names relative to an image folder): made and read.

hloc's readers (``parse_retrieval``, ``triangulation.import_matches``) split every line in two and
know no comments, so :func:`write_pairs` writes nothing else; :func:`read_pairs` also skips blank
lines and lines starting with ``#``. Names are relative POSIX paths without ``.``/``..`` parts, in
UTF-8 and without white space (which the format cannot hold); an image named twice in a pair, and a pair named
again (in either order, as hloc's ``find_unique_new_pairs`` drops it), are told apart from good lines.

The images of a folder: :func:`list_folder_images` (symbolic links followed, every folder readable or an
error). Retrieval-free pairs from them: :func:`exhaustive_pairs` (every pair once, ``n (n - 1) / 2``)
and :func:`sequential_pairs` (each image with the next ``n`` in sorted name order, for videos and
ordered captures). :func:`top_pairs` keeps each image's ``n`` best partners by any pair score
(retrieval similarity, shared 3D points, predicted overlap).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import numpy as np

from oetr.utils.files import write_text_atomically
from oetr.utils.text_fields import pairs_file_fields

# What hloc's extract_features globs for, and a few more formats OpenCV decodes (compared lower-case).
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")


@dataclass(frozen=True)
class PairLine:
    """A pair of a pairs file: its 1-based ``line`` and the two image names."""

    line: int
    name0: str
    name1: str


@dataclass
class PairsFile:
    """A read pairs file: its ``pairs`` (first occurrences, in file order) and ``duplicates`` (lines
    naming a pair again, in either order, skipped)."""

    path: Path
    pairs: list[PairLine]
    duplicates: list[int]


def check_name(name: str) -> str | None:
    """Why ``name`` cannot name an image in a pairs file, or ``None`` when it can."""
    if any(c.isspace() for c in name):
        return "white space in a name (hloc's pairs files split lines on it)"
    try:
        name.encode("utf-8")  # a file name's bytes that are not UTF-8 come as lone surrogates (os.fsdecode)
    except UnicodeEncodeError:
        return "a name that is not valid UTF-8 (a pairs file is UTF-8 text)"
    path = PurePosixPath(name)
    # as_posix() differs for "./a", "a//b", "a/./b" and "a/": one image, one spelling.
    if path.is_absolute() or "\\" in name or path.as_posix() != name or ".." in path.parts:
        return "not a relative path inside the images folder (no leading /, no . or .. parts)"
    return None


def read_pairs(path: str | Path) -> PairsFile:
    """Parse a pairs file.

    Raises:
        ValueError: an unreadable file, a line of other than two names (``FILE:LINE: ...``), a bad
            name, an image paired with itself, or no pair at all.
    """
    path = Path(path)
    pairs, duplicates, seen = [], [], set()
    for number, fields in pairs_file_fields(path):
        if len(fields) != 2:
            raise ValueError(f"{path}:{number}: expected 'name0 name1', got {len(fields)} fields")
        for name in fields:
            problem = check_name(name)
            if problem:
                raise ValueError(f"{path}:{number}: {name}: {problem}")
        name0, name1 = fields
        if name0 == name1:
            raise ValueError(f"{path}:{number}: pairs {name0} with itself")
        if (name0, name1) in seen or (name1, name0) in seen:
            duplicates.append(number)
            continue
        seen.add((name0, name1))
        pairs.append(PairLine(number, name0, name1))
    if not pairs:
        raise ValueError(f"{path}: no pairs (expected lines 'name0 name1')")
    return PairsFile(path, pairs, duplicates)


@dataclass
class FolderImages:
    """The images of a folder (:func:`list_folder_images`): ``names`` (sorted) and ``skipped_links`` (folder
    links to a folder already listed, relative POSIX paths)."""

    names: list[str]
    skipped_links: list[str]


def shown(path: str | Path) -> str:
    """``path`` as text that can always be printed: bytes that are not UTF-8 (which ``os.fsdecode`` turns into
    lone surrogates) as ``\\xNN`` escapes."""
    return os.fsencode(path).decode("utf-8", "backslashreplace")


def list_folder_images(folder: str | Path) -> FolderImages:
    """The image files under ``folder`` (:data:`IMAGE_SUFFIXES`), sub-folders included, hidden files and
    folders left out, named by their relative POSIX path (a link's own path, not its target's).

    Symbolic links are followed, files and folders alike, as ``oetr match`` and hloc open a name (a path under
    the folder; hloc's own listing, a ``**`` glob, does not descend into folder links on Python 3.11). Each real
    folder is listed once, the folder's own tree first, then the links in the order found: a folder link to a
    folder already listed (a loop to an ancestor, a second way to one folder) is skipped and counted. A link
    that leaves the folder is followed too: the names are what ``..`` checks see, the targets are the user's.

    Raises:
        ValueError: ``folder`` is not a folder, a folder under it cannot be listed (its images would be left
            out), a symbolic link leads nowhere (it may have been a folder of images), or a name cannot go into
            a pairs file (naming the image, as :func:`shown` prints it).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(f"{shown(folder)}: not a folder")
    names, links, skipped = [], [], []
    listed = {folder.resolve()}
    real = [PurePosixPath()]  # folders to list, relative to `folder`; links wait until the real tree is done
    while real or links:
        if not real:
            link = links.pop(0)
            target = (folder / link).resolve()
            if target in listed:
                skipped.append(link.as_posix())
                continue
            listed.add(target)
            real.append(link)
        files, folders, folder_links = _folder_entries(folder, real.pop())
        names += files
        for sub in folders:
            resolved = (folder / sub).resolve()
            if resolved not in listed:  # in a linked tree, a real folder may be listed already
                listed.add(resolved)
                real.append(sub)
        links += folder_links
    for name in names:
        if problem := check_name(name):
            raise ValueError(f"{shown(folder / name)}: {problem}; rename it")
    return FolderImages(sorted(names), sorted(skipped))


def _folder_entries(root: Path, relative: PurePosixPath) -> tuple[list[str], list[PurePosixPath], list[PurePosixPath]]:
    """The image names, real sub-folders and folder links of one folder, in name order, hidden ones left out."""
    path = root / relative
    files, folders, links = [], [], []
    try:
        with os.scandir(path) as scan:
            entries = sorted(scan, key=lambda e: e.name)
    except OSError as e:
        raise ValueError(
            f"{shown(path)}: cannot list the folder ({e.strerror or e}): its images would be left out"
        ) from e
    for entry in entries:
        if entry.name.startswith("."):
            continue
        # os.path.exists follows the link: False when its target is missing, out of reach or a loop of links
        if entry.is_symlink() and not os.path.exists(entry.path):  # maybe a folder of images: refused, not left out
            target = shown(os.readlink(entry))
            raise ValueError(f"{shown(entry.path)}: a symbolic link to nothing ({target}); mend or remove it")
        if entry.is_dir():
            (links if entry.is_symlink() else folders).append(relative / entry.name)
        elif entry.is_file() and Path(entry.name).suffix.lower() in IMAGE_SUFFIXES:
            files.append((relative / entry.name).as_posix())
    return files, folders, links


def folder_images(folder: str | Path) -> list[str]:
    """The sorted image names of :func:`list_folder_images`."""
    return list_folder_images(folder).names


def exhaustive_pairs(names: Sequence[str]) -> list[tuple[str, str]]:
    """Every pair of ``names`` once: ``(names[i], names[j])`` for ``i < j``."""
    return [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]]


def sequential_pairs(names: Sequence[str], n: int) -> list[tuple[str, str]]:
    """Each of ``names`` with the next ``n`` (fewer at the end)."""
    if n < 1:
        raise ValueError(f"--sequential needs at least 1 neighbour, got {n}")
    return [(a, b) for i, a in enumerate(names) for b in names[i + 1 : i + 1 + n]]


def top_pairs(names: Sequence[str], scores: np.ndarray, n: int) -> list[tuple[str, str]]:
    """Each image with its ``n`` highest-scoring partners, as unordered pairs listed once.

    Args:
        names: the ``m`` image names.
        scores: ``(m, m)`` pair scores, higher is better; ``-inf`` (or any non-finite value) marks a pair
            that must not be chosen (the diagonal is never chosen). Need not be symmetric: row ``i`` ranks
            image ``i``'s partners.
        n: partners per image (fewer where a row has fewer finite scores).
    Returns:
        ``(names[i], names[j])`` with ``i < j``, in order of first choice: images in ``names`` order, each
        one's partners best first, ties broken by name order. The same inputs give the same file.
    """
    if n < 1:
        raise ValueError(f"each image needs at least 1 partner, got {n}")
    scores = np.array(scores, dtype=np.float64)
    if scores.shape != (len(names), len(names)):
        raise ValueError(f"scores must be {len(names)} x {len(names)}, got {scores.shape}")
    np.fill_diagonal(scores, -np.inf)
    chosen: dict[tuple[int, int], None] = {}
    for i, row in enumerate(scores):
        order = np.argsort(-row, kind="stable")  # best first, ties in name order
        for j in order[np.isfinite(row[order])][:n].tolist():
            chosen.setdefault((min(i, j), max(i, j)), None)
    return [(names[i], names[j]) for i, j in chosen]


def write_pairs(path: str | Path, pairs: Sequence[tuple[str, str]]) -> None:
    """Write ``name0 name1`` lines, nothing else (hloc's readers know no comments), atomically.

    Raises:
        OSError: naming ``path`` (full disk, read-only folder); no file is left under ``path`` then.
    """
    write_text_atomically(path, "".join(f"{a} {b}\n" for a, b in pairs))
