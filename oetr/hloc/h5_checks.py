"""HDF5 files are untrusted input, like shards: a dataset is checked from its metadata before it is read.

A ``features.h5`` or ``matches.h5`` comes from other tools and other people. Its datasets declare their
shape and dtype in a few bytes, and reading one allocates what it declares: a 676 KB file can claim
``(1e9, 2)`` keypoints. :func:`read_dataset` refuses, before reading, anything that is not a dataset, of
another dtype kind (compound, string, object) or shape, or larger than the limits below, and after reading
non-finite floats. Every refusal is a ``ValueError`` naming the file, the group and the dataset.
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

MAX_KEYPOINTS = 1 << 22  # per image; hloc's dense matchers keep at most a few hundred thousand
MAX_DESCRIPTOR_SIZE = 4096  # values per descriptor (SIFT 128, SuperPoint 256, DISK 128)
FLOAT, INTEGER, NUMBER = "f", "iu", "fiu"  # numpy dtype kinds
KIND_NAMES = {FLOAT: "floats", INTEGER: "integers", NUMBER: "numbers"}


def read_dataset(
    group: h5py.Group,
    key: str,
    path: Path,
    owner: str,
    kinds: str,
    shape: tuple[int | None, ...],
    max_dim: int = MAX_KEYPOINTS,
) -> np.ndarray:
    """``group[key]`` read as a numpy array, once its metadata pass the checks.

    Args:
        group, key: where the dataset is.
        path, owner: the file and what the group is (``"image a.jpg"``, ``"pair a.jpg b.jpg"``), for messages.
        kinds: the numpy dtype kinds accepted (:data:`FLOAT`, :data:`INTEGER`, :data:`NUMBER`).
        shape: the shape expected, an ``int`` where the size is known, ``None`` where any size up to
            ``max_dim`` is.
    Raises:
        ValueError: naming ``path``, ``owner`` and ``key``: not a dataset, another dtype or shape, a size above
            the limit, or (floats) non-finite values.
    """
    where = f"{path}: {owner}: {key}"
    dataset = group.get(key)
    if not isinstance(dataset, h5py.Dataset):
        raise ValueError(f"{where}: not a dataset")
    dtype, declared = dataset.dtype, dataset.shape
    if dtype.kind not in kinds or dtype.fields is not None or dtype.itemsize > 8:
        raise ValueError(f"{where}: dtype {dtype}, not {KIND_NAMES[kinds]}")
    if declared is None or len(declared) != len(shape):
        raise ValueError(f"{where}: shape {declared}, not {len(shape)}-dimensional")
    for size, want in zip(declared, shape, strict=True):
        if (want is not None and size != want) or (want is None and size > max_dim):
            expected = ", ".join(f"N <= {max_dim:,}" if w is None else str(w) for w in shape)
            raise ValueError(f"{where}: shape {declared}, not ({expected})")
    data = dataset[()]
    if dtype.kind == "f" and not np.isfinite(data).all():
        raise ValueError(f"{where}: non-finite values")
    return data
