"""Descriptor matching by mutual nearest neighbours (L2, angle or Hamming), with Lowe's optional ratio test.

The ``angle`` distance is COLMAP's, for unit descriptors: the angle between them (``acos`` of their dot product),
with the ratio test on angles and an optional largest angle (COLMAP: ratio 0.8, at most 0.7 rad). Angles keep more
matches than Euclidean distances at the same ratio (the chord ``2 sin(a / 2)`` of an angle grows more slowly), and
the nearest neighbours are the same.

L2 matching (:func:`l2_mutual_nearest_neighbours`) goes through image 0's descriptors in blocks of
:data:`BLOCK_BYTES` of distances, so that its memory stays bounded whatever the keypoint budget (16384 x 16384
float32 distances would take 1 GiB, and as much again for each temporary) and each block stays in cache; it
gives the matches of :func:`mutual_nearest_neighbours` on :func:`l2_distances` (tested). Its products run on one
BLAS thread (:func:`oetr.utils.blas.blas_on_one_thread`: nothing left spinning for the next image's detection), and
image 1's nearest neighbours come from :func:`column_argmin`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oetr.matchers.base import Features
from oetr.utils.blas import blas_on_one_thread


def column_argmin(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each column of an ``(N, M)`` array (``N >= 1``): the row of its smallest value (ties: the lowest row)
    and that value, ``(M,)`` each: ``values.argmin(axis=0)`` and ``values.min(axis=0)``, to the bit (NaN
    included), in a tenth of the time (numpy's argmin along the first axis of a row-major array walks it column
    by column: 33 ms for 2048 x 2048 float32, against 3 ms here)."""
    smallest = values.min(axis=0)
    rows, cols = np.divmod(np.flatnonzero(values == smallest), values.shape[1])
    found, first = np.unique(cols, return_index=True)  # flat indices ascend: a column's first hit is its lowest row
    index = np.zeros(values.shape[1], np.int64)
    index[found] = rows[first]
    if len(found) < values.shape[1]:  # columns whose minimum is NaN (equal to nothing): argmin's first NaN
        missing = np.setdiff1d(np.arange(values.shape[1]), found)
        index[missing] = values[:, missing].argmin(axis=0)
    return index, smallest


def mutual_nearest_neighbours(distances: np.ndarray, ratio: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Matches from an ``(N, M)`` distance matrix: mutual nearest neighbours, optionally passing
    Lowe's ratio test (nearest / second-nearest distance < ``ratio``, in image 0's row).

    Returns ``(K, 2)`` index pairs and ``(K,)`` scores ``= -distance``.
    """
    nn01 = np.argmin(distances, axis=1)
    nn10, _ = column_argmin(distances)
    idx0 = np.arange(len(distances))
    keep = nn10[nn01] == idx0
    if ratio is not None and distances.shape[1] > 1:
        two = np.partition(distances, 1, axis=1)[:, :2]
        keep &= two[:, 0] < ratio * two[:, 1]
    idx0 = idx0[keep]
    matches = np.stack([idx0, nn01[idx0]], axis=1)
    return matches, -distances[idx0, nn01[idx0]]


BLOCK_BYTES = 32 << 20  # float32 distances of one block of image 0's descriptors against all of image 1's


def l2_mutual_nearest_neighbours(
    d0: np.ndarray, d1: np.ndarray, ratio: float | None = None, angular: bool = False, max_angle: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`mutual_nearest_neighbours` of the Euclidean distances between the rows of ``d0`` ``(N, D)`` and
    ``d1`` ``(M, D)``, computed block by block: ``(K, 2)`` index pairs (image 0's order) and ``(K,)`` scores
    ``= -distance``. The ratio test compares squared distances (``d1^2 < ratio^2 d2^2``, the same test).

    ``angular`` (unit descriptors): the distance is the angle between the descriptors (radians, ``acos(1 - d^2 /
    2)``) for the ratio test, ``max_angle`` and the scores, as COLMAP's matcher."""
    d0, d1 = np.ascontiguousarray(d0, np.float32), np.ascontiguousarray(d1, np.float32)
    n, m = len(d0), len(d1)
    if not n or not m:
        return np.zeros((0, 2), np.int64), np.zeros(0, np.float32)
    norms0, norms1 = np.einsum("ij,ij->i", d0, d0), np.einsum("ij,ij->i", d1, d1)
    nn01 = np.empty(n, np.int64)
    best01, second01 = np.empty(n, np.float32), np.full(n, np.inf, np.float32)
    best10, nn10 = np.full(m, np.inf, np.float32), np.zeros(m, np.int64)
    rows = max(1, BLOCK_BYTES // (4 * m))
    with blas_on_one_thread():
        for start in range(0, n, rows):
            stop = min(n, start + rows)
            # squared distances less the row's own norm: the same order along a row, one pass cheaper
            block = d0[start:stop] @ d1.T
            block *= -2
            block += norms1[None]
            local = np.arange(stop - start)
            nearest = block.argmin(axis=1)
            nn01[start:stop] = nearest
            best01[start:stop] = block[local, nearest] + norms0[start:stop]
            if ratio is not None and m > 1:
                block[local, nearest] = np.inf
                second01[start:stop] = block.min(axis=1) + norms0[start:stop]
                block[local, nearest] = best01[start:stop] - norms0[start:stop]
            block += norms0[start:stop, None]  # full squared distances, for image 1's nearest
            column, value = column_argmin(block)
            better = value < best10
            best10[better], nn10[better] = value[better], column[better] + start
    idx0 = np.arange(n)
    keep = nn10[nn01] == idx0
    if angular:
        best, second = (np.arccos(np.clip(1 - np.maximum(d, 0) / 2, -1, 1)) for d in (best01, second01))
        if max_angle is not None:
            keep &= best <= max_angle
    else:
        best, second = np.sqrt(np.maximum(best01, 0)), np.sqrt(np.maximum(second01, 0))
    if ratio is not None and m > 1:
        keep &= best < ratio * second
    idx0 = idx0[keep]
    return np.stack([idx0, nn01[idx0]], axis=1), -best[idx0]


def l2_distances(d0: np.ndarray, d1: np.ndarray) -> np.ndarray:
    """``(N, M)`` Euclidean distances between rows of ``d0`` and ``d1``."""
    d0, d1 = d0.astype(np.float32), d1.astype(np.float32)
    sq = np.sum(d0**2, 1)[:, None] + np.sum(d1**2, 1)[None] - 2 * d0 @ d1.T
    return np.sqrt(np.maximum(sq, 0))


def hamming_distances(d0: np.ndarray, d1: np.ndarray) -> np.ndarray:
    """``(N, M)`` Hamming distances between binary descriptors packed in uint8 rows."""
    b0 = np.unpackbits(d0, axis=1).astype(np.float32)
    b1 = np.unpackbits(d1, axis=1).astype(np.float32)
    with blas_on_one_thread():
        product = b0 @ b1.T
    return b0.sum(1)[:, None] + b1.sum(1)[None] - 2 * product  # |a xor b| = |a| + |b| - 2 a.b


@dataclass
class NearestNeighbour:
    """Mutual nearest neighbours under ``distance`` (``"l2"``, ``"angle"`` for unit descriptors, or ``"hamming"``),
    optional ratio test, and (``angle``) an optional largest angle in radians."""

    distance: str = "l2"
    ratio: float | None = None
    max_angle: float | None = None

    def __call__(self, features0: Features, features1: Features, size0, size1) -> tuple[np.ndarray, np.ndarray]:
        if self.distance in ("l2", "angle"):
            angular = self.distance == "angle"
            d0, d1 = features0.descriptors, features1.descriptors
            return l2_mutual_nearest_neighbours(d0, d1, self.ratio, angular, self.max_angle)
        distances = hamming_distances(features0.descriptors, features1.descriptors)
        return mutual_nearest_neighbours(distances, self.ratio)
