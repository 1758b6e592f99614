"""Pairs from an existing COLMAP model: each image with the images sharing the most 3D points with it (as
hloc's ``pairs_from_covisibility``), for matching again with other features or at another size. The model is read
by :func:`oetr.data.colmap_model.read_colmap_model` (checked before pycolmap reads it)."""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence

import numpy as np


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
