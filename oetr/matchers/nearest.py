"""Descriptor matching by mutual nearest neighbours (L2 or Hamming), with Lowe's optional ratio test."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oetr.matchers.base import Features


def mutual_nearest_neighbours(distances: np.ndarray, ratio: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Matches from an ``(N, M)`` distance matrix: mutual nearest neighbours, optionally passing
    Lowe's ratio test (nearest / second-nearest distance < ``ratio``, in image 0's row).

    Returns ``(K, 2)`` index pairs and ``(K,)`` scores ``= -distance``.
    """
    nn01 = np.argmin(distances, axis=1)
    nn10 = np.argmin(distances, axis=0)
    idx0 = np.arange(len(distances))
    keep = nn10[nn01] == idx0
    if ratio is not None and distances.shape[1] > 1:
        two = np.partition(distances, 1, axis=1)[:, :2]
        keep &= two[:, 0] < ratio * two[:, 1]
    idx0 = idx0[keep]
    matches = np.stack([idx0, nn01[idx0]], axis=1)
    return matches, -distances[idx0, nn01[idx0]]


def l2_distances(d0: np.ndarray, d1: np.ndarray) -> np.ndarray:
    """``(N, M)`` Euclidean distances between rows of ``d0`` and ``d1``."""
    d0, d1 = d0.astype(np.float32), d1.astype(np.float32)
    sq = np.sum(d0**2, 1)[:, None] + np.sum(d1**2, 1)[None] - 2 * d0 @ d1.T
    return np.sqrt(np.maximum(sq, 0))


def hamming_distances(d0: np.ndarray, d1: np.ndarray) -> np.ndarray:
    """``(N, M)`` Hamming distances between binary descriptors packed in uint8 rows."""
    b0 = np.unpackbits(d0, axis=1).astype(np.float32)
    b1 = np.unpackbits(d1, axis=1).astype(np.float32)
    return b0.sum(1)[:, None] + b1.sum(1)[None] - 2 * b0 @ b1.T  # |a xor b| = |a| + |b| - 2 a.b


@dataclass
class NearestNeighbour:
    """Mutual nearest neighbours under ``distance`` (``"l2"`` or ``"hamming"``), optional ratio test."""

    distance: str = "l2"
    ratio: float | None = None

    def __call__(self, features0: Features, features1: Features, size0, size1) -> tuple[np.ndarray, np.ndarray]:
        distances = {"l2": l2_distances, "hamming": hamming_distances}[self.distance]
        return mutual_nearest_neighbours(distances(features0.descriptors, features1.descriptors), self.ratio)
