"""Pair sampling: overlap range, balance over overlap bins, per-scene quotas, seeds.

Everything random draws from :func:`scene_rng`, seeded by the build seed and the scene id, so a
scene's pairs do not depend on which other scenes are built, in what order, or by how many workers.
"""

from __future__ import annotations

import zlib

import numpy as np


def scene_rng(seed: int, scene_id: str, stage: str) -> np.random.Generator:
    """A generator for one stage of one scene (``crc32``, not ``hash``: stable across processes)."""
    return np.random.default_rng([seed, zlib.crc32(scene_id.encode()), zlib.crc32(stage.encode())])


def balanced_sample(values: np.ndarray, n: int, edges: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Indices of at most ``n`` items, spread as evenly as possible over the bins ``edges``.

    Items outside ``[edges[0], edges[-1]]`` are never picked. Each bin gets an equal share of
    ``n``; bins with fewer items than their share give the rest to the others (water-filling).
    Returns the picked indices sorted ascending.
    """
    values = np.asarray(values, dtype=np.float64)
    which = np.digitize(values, edges[1:-1])  # bin index, the last bin closed on the right
    in_range = (values >= edges[0]) & (values <= edges[-1])
    members = [rng.permutation(np.flatnonzero(in_range & (which == b))) for b in range(len(edges) - 1)]
    quota = np.zeros(len(members), np.int64)
    left = min(n, sum(len(m) for m in members))
    while left > 0:
        open_bins = [b for b, m in enumerate(members) if len(m) > quota[b]]
        share, extra = divmod(left, len(open_bins))
        for rank, b in enumerate(open_bins):
            take = min(share + (rank < extra), len(members[b]) - quota[b])
            quota[b] += take
            left -= take
    picked = np.concatenate([m[:q] for m, q in zip(members, quota, strict=True)]) if members else np.zeros(0)
    return np.sort(picked.astype(np.int64))


def overlap_edges(min_overlap: float, max_overlap: float, bins: int) -> np.ndarray:
    """``bins + 1`` equally spaced bin edges over ``[min_overlap, max_overlap]``."""
    if not 0 <= min_overlap < max_overlap <= 1:
        raise ValueError(f"need 0 <= min_overlap < max_overlap <= 1, got {min_overlap}, {max_overlap}")
    if bins < 1:
        raise ValueError(f"need at least one overlap bin, got {bins}")
    return np.linspace(min_overlap, max_overlap, bins + 1)
