"""hloc's pairs files (``name0 name1`` a line, names relative to an image folder): made and read.

hloc's readers (``parse_retrieval``, ``triangulation.import_matches``) split every line in two and
know no comments, so :func:`write_pairs` writes nothing else; :func:`read_pairs` also skips blank
lines and lines starting with ``#``. Names are relative POSIX paths without ``.``/``..`` parts and
without white space (which the format cannot hold); an image named twice in a pair, and a pair named
again (in either order, as hloc's ``find_unique_new_pairs`` drops it), are told apart from good lines.

Retrieval-free pairs from a folder: :func:`exhaustive_pairs` (every pair once, ``n (n - 1) / 2``)
and :func:`sequential_pairs` (each image with the next ``n`` in sorted name order, for videos and
ordered captures). :func:`top_pairs` keeps each image's ``n`` best partners by any pair score
(retrieval similarity, shared 3D points, predicted overlap).
"""

from __future__ import annotations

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


def folder_images(folder: str | Path) -> list[str]:
    """Names (relative POSIX paths, sorted) of the image files under ``folder``, sub-folders
    included, hidden files and folders left out.

    Raises:
        ValueError: ``folder`` is not a folder, or an image's name cannot go into a pairs file.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(f"{folder}: not a folder")
    names = []
    for path in folder.rglob("*"):
        relative = path.relative_to(folder)
        if any(part.startswith(".") for part in relative.parts) or path.suffix.lower() not in IMAGE_SUFFIXES:
            continue
        if path.is_file():
            names.append(relative.as_posix())
    for name in names:
        problem = check_name(name)
        if problem:
            raise ValueError(f"{folder / name}: {problem}")
    return sorted(names)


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
