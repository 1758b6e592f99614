"""The photographs that texture synthetic worlds, split once and for all into training and held-out sets.

A photo belongs to the held-out set when the SHA-1 of its file name, read as a number, is divisible
by :data:`HELDOUT_MODULUS` (about one photo in five). The rule depends on the name alone, so it gives
the same split on every machine, for any subset of a folder, and a photo added later never moves
another one across. Training data is rendered from ``train`` photos only; the held-out evaluation
scenes and homography pairs from ``heldout`` photos only, so that a model is measured on pictures it
has never seen.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from datagen.errors import BadInputError
from datagen.io import IMAGE_SUFFIXES

HELDOUT_MODULUS = 5
PHOTO_SPLITS = ("train", "heldout", "all")


def is_heldout(name: str) -> bool:
    """Whether the photo file ``name`` (no folder) is in the held-out set."""
    return int(hashlib.sha1(name.encode()).hexdigest(), 16) % HELDOUT_MODULUS == 0


def photo_files(folder: str | Path, split: str = "all") -> list[Path]:
    """The image files of ``folder`` in ``split`` (``train``, ``heldout`` or ``all``), sorted by name.

    Raises:
        ValueError: an unknown split; BadInputError: no image of that split in the folder.
    """
    if split not in PHOTO_SPLITS:
        raise ValueError(f"unknown photo split {split!r}; choose one of {', '.join(PHOTO_SPLITS)}")
    folder = Path(folder)
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES) if folder.is_dir() else []
    if split != "all":
        files = [p for p in files if is_heldout(p.name) == (split == "heldout")]
    if not files:
        raise BadInputError(folder, f"texture folder holds no images (photo split {split!r})", "no-textures")
    return files
