"""Pairs from an existing COLMAP model: each image with the images sharing the most 3D points with it (as
hloc's ``pairs_from_covisibility``), for matching again with other features or at another size."""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import numpy as np

MODEL_FILES = ("cameras", "images", "points3D")  # each as .bin or .txt


def read_model(model_dir: str | Path):
    """The ``pycolmap.Reconstruction`` in ``model_dir``.

    Raises:
        ValueError: no folder, no COLMAP model in it, or one pycolmap cannot read (the message names it).
    """
    import cv2  # noqa: F401  (before pycolmap: the other order breaks cv2's PNG writing)
    import pycolmap

    model_dir = Path(model_dir)
    if not model_dir.is_dir():
        raise ValueError(f"{model_dir}: no such model folder")
    missing = [f for f in MODEL_FILES if not any((model_dir / f"{f}{s}").is_file() for s in (".bin", ".txt"))]
    if missing:
        raise ValueError(f"{model_dir}: not a COLMAP model (no {', '.join(f + '.bin/.txt' for f in missing)})")
    try:
        return pycolmap.Reconstruction(str(model_dir))
    except Exception as e:  # pycolmap raises its own errors (ValueError, RuntimeError) for a broken file
        raise ValueError(f"{model_dir}: not a readable COLMAP model ({type(e).__name__}: {e})") from e


def shared_points(reconstruction, names: Sequence[str]) -> np.ndarray:
    """``(n, n)`` number of 3D points of ``reconstruction`` seen by both images of each pair of ``names``
    (0 on the diagonal and for images the model does not hold)."""
    index = {name: i for i, name in enumerate(names)}
    counts = np.zeros((len(names), len(names)))
    for point in reconstruction.points3D.values():
        seen = Counter(reconstruction.images[e.image_id].name for e in point.track.elements)
        rows = sorted(index[name] for name in seen if name in index)
        for a in rows:
            for b in rows:
                if a != b:
                    counts[a, b] += 1
    return counts


def model_images(reconstruction) -> list[str]:
    """Names of the registered images of ``reconstruction``, sorted."""
    return sorted(image.name for image in reconstruction.images.values() if image.has_pose)
