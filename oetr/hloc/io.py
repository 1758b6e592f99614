"""hloc's feature and match files (``features.h5``, ``matches.h5``): writers and readers.

What hloc writes, checked against its source (``hloc/extract_features.py``, ``match_features.py``,
``utils/parsers.py``, ``utils/io.py``, ``triangulation.py``):

``features.h5``: one group per image, named by the image's path relative to the image folder (a
name with ``/`` makes nested groups, which ``file[name]`` reads back), holding

* ``keypoints`` ``(N, 2)`` ``(x, y)``: float32 (``as_half=False``) or float16 (``as_half=True``,
  the default of ``extract_features.main``); attribute ``uncertainty``: the detector's noise in
  original pixels (``detection_noise * mean resize scale``; readers take 1 when it is absent);
* ``descriptors`` ``(D, N)`` (transposed: one *column* per keypoint), float32 or float16;
* ``scores`` ``(N,)`` detection scores, float32 or float16;
* ``image_size`` ``(2,)`` int64 ``(W, H)`` of the original image.

``matches.h5``: one group per pair, named ``names_to_pair(name0, name1)`` = ``name0 + "/" + name1``
with every ``/`` *inside* a name replaced by ``-`` (so a pair is group ``name1`` inside group
``name0``); the legacy format, which hloc's readers still fall back to, joined the same two names
with ``_`` into one flat group. A reader looks for ``(name0, name1)``, then ``(name1, name0)``
(and swaps the columns), then both legacy names. Each group holds

* ``matches0`` ``(N0,)`` int16 (``.short()``): for each keypoint of image 0, the index of its match
  among image 1's keypoints, or -1;
* ``matching_scores0`` ``(N0,)`` float16 (``.half()``): its score (0 where unmatched).

Here, ``matches0`` is int16 as hloc writes it whenever image 1 has at most 32768 keypoints, and int32
beyond (int16 would wrap the indices; hloc's ``match_dense.py`` writes int32 too, and every reader
of the layout takes any integer type). Keypoints, descriptors and scores are written as
``as_half=False`` writes them (float32; uint8 descriptors, ORB's, stay uint8): float16 keypoints
are 0.5 px apart above 1024 px and 1 px above 2048 px, too coarse for triangulation.

Pixel convention. hloc's keypoints put ``(0, 0)`` at the *centre* of the top-left pixel (OpenCV's
convention): ``extract_features`` rescales them with ``(kp + 0.5) * scale - 0.5``, and its COLMAP
import (``triangulation.import_features``, used by ``reconstruction.main``) adds 0.5 to reach
COLMAP's convention, where ``(0, 0)`` is the top-left *corner* of the image. This package works in
COLMAP's convention, so :func:`write_features` subtracts 0.5 and :func:`read_colmap_keypoints`
adds it back: files written here are read by hloc (and by :func:`read_keypoints`) exactly as its
own, and a COLMAP database filled by hloc from them holds this package's keypoints. Writers and readers of both
files share what they know of hloc's layout here, in one place (why it is not split into writers and readers).
"""

from __future__ import annotations

import io
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from oetr.hloc.h5_checks import FLOAT, INTEGER, MAX_DESCRIPTOR_SIZE, NUMBER, read_dataset
from oetr.utils.files import replace_atomically

HLOC_TO_COLMAP = 0.5  # px added to hloc's keypoints to get COLMAP's (module docstring)
INT16_INDICES = 2**15  # matches0 stays int16 while image 1 has at most this many keypoints


@dataclass
class ImageFeatures:
    """One image's local features, in this package's conventions.

    Attributes:
        keypoints: ``(N, 2)`` float64 ``(x, y)`` pixels, COLMAP convention (``(0, 0)`` the top-left corner).
        descriptors: ``(N, D)`` descriptors, one *row* per keypoint (float32, or uint8 for binary ones).
        scores: ``(N,)`` float32 detection scores (higher is stronger).
        size: ``(W, H)`` of the original image, pixels.
        uncertainty: keypoint noise in original pixels (hloc's ``uncertainty`` attribute), or ``None``.
    """

    keypoints: np.ndarray
    descriptors: np.ndarray
    scores: np.ndarray
    size: tuple[int, int]
    uncertainty: float | None = None


@dataclass
class PairIndices:
    """The matches of one pair as indices into both images' keypoints.

    Attributes:
        name0, name1: the images (names as in ``features.h5``).
        matches: ``(M, 2)`` int index pairs ``(i into image 0, j into image 1)``, one-to-one.
        scores: ``(M,)`` match scores, higher is better (the matcher's scale).
    """

    name0: str
    name1: str
    matches: np.ndarray
    scores: np.ndarray


def names_to_pair(name0: str, name1: str, separator: str = "/") -> str:
    """hloc's group name of a pair in ``matches.h5``: the names, ``/`` in them replaced by ``-``,
    joined by ``separator`` (``"/"``; the legacy format used ``"_"``, :func:`names_to_pair_old`)."""
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def names_to_pair_old(name0: str, name1: str) -> str:
    """hloc's legacy (flat) group name of a pair."""
    return names_to_pair(name0, name1, separator="_")


def to_hloc(xy: np.ndarray) -> np.ndarray:
    """``(N, 2)`` COLMAP-convention pixels -> hloc's (pixel centres at integers)."""
    return np.asarray(xy, np.float64) - HLOC_TO_COLMAP


def to_colmap(xy: np.ndarray) -> np.ndarray:
    """``(N, 2)`` hloc-convention pixels -> COLMAP's (``(0, 0)`` the top-left corner of the image)."""
    return np.asarray(xy, np.float64) + HLOC_TO_COLMAP


def _replace_atomically(path: Path, write) -> None:
    """Run ``write(h5py.File)`` on a file that replaces ``path`` once complete (an interrupted or failed write
    leaves the previous file, or none).

    HDF5 builds the file in memory (as many bytes as the file) and Python writes those to disk. HDF5 must never
    see a write fail: after one it can close neither the file nor its objects, and the process segfaults at
    exit (h5py 3.8 in our tests; h5py issues 914, 2160), its own driver and Python file objects alike.

    Raises:
        OSError: naming ``path`` (full disk, read-only folder, file size limit).
    """
    image = io.BytesIO()
    with h5py.File(image, "w", libver="latest") as f:
        write(f)
    view = image.getbuffer()
    try:
        replace_atomically(path, lambda file: file.write(view))
    finally:
        view.release()


def write_features(path: str | Path, features: Mapping[str, ImageFeatures]) -> None:
    """Write ``features.h5`` (replacing the file) in hloc's layout, one group per image name.

    Raises:
        ValueError: arrays of inconsistent shapes.
    """

    def write(f: h5py.File) -> None:
        for name, feats in features.items():
            n = len(feats.keypoints)
            keypoints = np.asarray(feats.keypoints, np.float64).reshape(-1, 2)
            descriptors = np.asarray(feats.descriptors)
            if descriptors.ndim != 2 or len(descriptors) != n or np.shape(feats.scores) != (n,):
                shapes = f"descriptors {descriptors.shape}, scores {np.shape(feats.scores)}"
                raise ValueError(f"image {name}: {n} keypoints but {shapes}")
            if descriptors.dtype != np.uint8:
                descriptors = descriptors.astype(np.float32)
            group = f.create_group(name)
            group.create_dataset("keypoints", data=to_hloc(keypoints).astype(np.float32))
            group.create_dataset("descriptors", data=np.ascontiguousarray(descriptors.T))
            group.create_dataset("scores", data=np.asarray(feats.scores, np.float32))
            group.create_dataset("image_size", data=np.asarray(feats.size, np.int64))
            if feats.uncertainty is not None:
                group["keypoints"].attrs["uncertainty"] = float(feats.uncertainty)

    _replace_atomically(Path(path), write)


def write_matches(path: str | Path, pairs: Iterable[PairIndices], num_keypoints: Mapping[str, int]) -> None:
    """Write ``matches.h5`` (replacing the file) in hloc's layout: per pair ``matches0`` of length
    ``num_keypoints[name0]`` and ``matching_scores0`` (module docstring for the dtypes).

    Raises:
        ValueError: a pair written twice (in either order), or indices outside the images' keypoints.
    """

    def write(f: h5py.File) -> None:
        for pair in pairs:
            key = names_to_pair(pair.name0, pair.name1)
            if key in f or names_to_pair(pair.name1, pair.name0) in f:
                # Also two pairs whose names differ only in "/" against "-" (hloc's names mix them up).
                raise ValueError(f"pair {pair.name0} {pair.name1}: group {key} written twice (one per pair)")
            n0, n1 = num_keypoints[pair.name0], num_keypoints[pair.name1]
            matches = np.asarray(pair.matches, np.int64).reshape(-1, 2)
            if len(matches) and (matches.min() < 0 or matches[:, 0].max() >= n0 or matches[:, 1].max() >= n1):
                raise ValueError(f"pair {pair.name0} {pair.name1}: match indices outside {n0} and {n1} keypoints")
            matches0 = np.full(n0, -1, np.int16 if n1 <= INT16_INDICES else np.int32)
            matches0[matches[:, 0]] = matches[:, 1]
            scores0 = np.zeros(n0, np.float16)
            scores0[matches[:, 0]] = np.asarray(pair.scores, np.float64)
            group = f.create_group(key)
            group.create_dataset("matches0", data=matches0)
            group.create_dataset("matching_scores0", data=scores0)

    _replace_atomically(Path(path), write)


def _group(f: h5py.File, name: str, path: Path) -> h5py.Group:
    group = f.get(name)
    if not isinstance(group, h5py.Group) or "keypoints" not in group:
        raise ValueError(f"{path}: no features of image {name}")
    return group


def _keypoints(group: h5py.Group, name: str, path: Path) -> np.ndarray:
    return read_dataset(group, "keypoints", path, f"image {name}", FLOAT, (None, 2)).astype(np.float64)


def read_keypoints(path: str | Path, name: str) -> np.ndarray:
    """``(N, 2)`` float64 keypoints of image ``name`` as stored: hloc's convention (pixel centres at
    integers), what hloc's ``get_keypoints`` returns. :func:`read_colmap_keypoints` for COLMAP's.

    Raises:
        ValueError: no such image in the file, or keypoints of another shape.
    """
    path = Path(path)
    with h5py.File(path, "r") as f:
        return _keypoints(_group(f, name, path), name, path)


def read_colmap_keypoints(path: str | Path, name: str) -> np.ndarray:
    """``(N, 2)`` float64 keypoints of image ``name`` in COLMAP's convention (``(0, 0)`` the top-left
    corner of the image): what goes into a COLMAP database (hloc adds the same 0.5)."""
    return to_colmap(read_keypoints(path, name))


def read_features(path: str | Path, name: str) -> ImageFeatures:
    """Everything stored of image ``name``, in this package's conventions (COLMAP keypoints,
    descriptors one row per keypoint; scores of ones when the file has none).

    Raises:
        ValueError: no such image, or datasets of inconsistent shapes.
    """
    path = Path(path)
    owner = f"image {name}"
    with h5py.File(path, "r") as f:
        group = _group(f, name, path)
        keypoints = _keypoints(group, name, path)
        n = len(keypoints)
        if "descriptors" in group:
            descriptors = read_dataset(group, "descriptors", path, owner, NUMBER, (None, n), MAX_DESCRIPTOR_SIZE).T
        else:
            descriptors = np.zeros((n, 0), np.float32)
        scores = read_dataset(group, "scores", path, owner, FLOAT, (n,)) if "scores" in group else np.ones(n)
        if "image_size" not in group:
            raise ValueError(f"{path}: image {name} has no image_size (W, H)")
        size = read_dataset(group, "image_size", path, owner, INTEGER, (2,))
        uncertainty = group["keypoints"].attrs.get("uncertainty")
    if size.min() < 1:
        raise ValueError(f"{path}: image {name}: image_size {size.tolist()}, not a size in pixels")
    value = np.asarray(uncertainty)
    if uncertainty is not None and not (value.shape == () and value.dtype.kind in "fiu" and np.isfinite(value)):
        raise ValueError(f"{path}: image {name}: keypoints uncertainty {uncertainty!r}, not a finite number")
    return ImageFeatures(
        to_colmap(keypoints),
        descriptors,
        scores.astype(np.float32),
        (int(size[0]), int(size[1])),
        None if uncertainty is None else float(uncertainty),
    )


def list_images(path: str | Path) -> list[str]:
    """The names of the images with keypoints in a ``features.h5``, sorted."""
    names = []

    def visit(name: str, obj) -> None:
        if isinstance(obj, h5py.Group) and isinstance(obj.get("keypoints"), h5py.Dataset):
            names.append(name)

    with h5py.File(Path(path), "r") as f:
        f.visititems(visit)
    return sorted(names)


def find_pair(f: h5py.File, name0: str, name1: str) -> tuple[str, bool] | None:
    """The group of pair ``(name0, name1)`` in an open ``matches.h5`` and whether it is stored the
    other way round, looked for as hloc does (current names, then legacy ones); ``None`` if absent."""
    for key, reverse in (
        (names_to_pair(name0, name1), False),
        (names_to_pair(name1, name0), True),
        (names_to_pair_old(name0, name1), False),
        (names_to_pair_old(name1, name0), True),
    ):
        if isinstance(f.get(key), h5py.Group) and "matches0" in f[key]:
            return key, reverse
    return None


def read_matches(
    path: str | Path, name0: str, name1: str, num_keypoints: tuple[int, int] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The matches of pair ``(name0, name1)``, in either order or the legacy format, as hloc's
    ``get_matches`` reads them.

    Args:
        num_keypoints: ``(N0, N1)``, the keypoints of both images: ``matches0`` must have one entry per
            keypoint of its first image and indices below the other's count (checked before reading).
    Returns:
        ``(M, 2)`` int64 indices ``(into name0's keypoints, into name1's)`` and ``(M,)`` float32 scores
        (ones where the file has no ``matching_scores0``).
    Raises:
        ValueError: the pair is not in the file, or its datasets have other shapes, dtypes or indices.
    """
    path = Path(path)
    with h5py.File(path, "r") as f:
        found = find_pair(f, name0, name1)
        if found is None:
            raise ValueError(f"{path}: no matches of the pair {name0} {name1} (in either order)")
        key, reverse = found
        n0, n1 = (None, None) if num_keypoints is None else num_keypoints[::-1] if reverse else num_keypoints
        owner = f"pair {key}"
        matches0 = read_dataset(f[key], "matches0", path, owner, INTEGER, (n0,))
        if "matching_scores0" in f[key]:
            scores0 = read_dataset(f[key], "matching_scores0", path, owner, FLOAT, (len(matches0),))
        else:
            scores0 = np.ones(len(matches0))
    if len(matches0) and matches0.min() < -1:  # e.g. indices that wrapped around in int16
        raise ValueError(f"{path}: pair {key} has negative indices other than -1 in matches0")
    if n1 is not None and len(matches0) and matches0.max() >= n1:
        raise ValueError(f"{path}: pair {key}: matches0 indices beyond the {n1} keypoints of its second image")
    idx = np.flatnonzero(matches0 != -1)
    matches = np.stack([idx, matches0[idx].astype(np.int64)], axis=1)
    if reverse:
        matches = matches[:, ::-1].copy()
    return matches, scores0[idx].astype(np.float32)


def list_pairs(path: str | Path, names: Iterable[str]) -> list[tuple[str, str]]:
    """The pairs stored in a ``matches.h5`` among images ``names`` (e.g. :func:`list_images` of its
    ``features.h5``), in the file's order, as ``(name0, name1)`` the way they are stored.

    Raises:
        ValueError: two of ``names`` have one group name (``a/b.jpg`` and ``a-b.jpg``), or the file holds
            a pair group that is not a pair of ``names`` (e.g. legacy ``name0_name1`` groups: give the
            pairs file instead).
    """
    path = Path(path)
    by_group: dict[str, str] = {}
    for name in names:
        group = name.replace("/", "-")
        if by_group.setdefault(group, name) != name:
            raise ValueError(f"{path}: images {by_group[group]} and {name} have the same pair group name {group}")
    pairs = []
    with h5py.File(path, "r") as f:
        for group0, first in f.items():
            if not isinstance(first, h5py.Group):
                continue
            for group1, pair in first.items():
                if not (isinstance(pair, h5py.Group) and "matches0" in pair):
                    continue
                if group0 not in by_group or group1 not in by_group:
                    raise ValueError(f"{path}: pair group {group0}/{group1} names no pair of its features' images")
                pairs.append((by_group[group0], by_group[group1]))
    return pairs
