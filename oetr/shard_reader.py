"""Reading datagen's webdataset shards: which shards a spec names, and what a raw sample decodes to.

The one reader behind training, ``oetr evaluate``, the box report and ``datagen show``. The layout
of a sample and of its record is :mod:`oetr.records`; a build folder's ``manifest.json`` lists each
split's shards under ``splits.<split>.shards`` (paths relative to the folder) and their pair count
under ``splits.<split>.pairs``.
"""

from __future__ import annotations

import glob
import io
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from oetr.image_io import decode_image
from oetr.records import DEPTH_FIELDS, IMAGE_FIELDS, META_FIELD, PairRecord

MANIFEST = "manifest.json"
# Specs webdataset opens itself (commands and URLs): never globbed or checked on the local disk.
REMOTE_PREFIXES = ("pipe:", "http:", "https:", "gs:", "s3:")


class ShardSpecError(ValueError):
    """A shard spec that names no usable shards; the message names the file or pattern."""


class BadSampleError(ValueError):
    """A shard sample that cannot be used.

    Attributes:
        key: the sample's key; reason: a short key for skip counts (``bad-record``, ``bad-image``,
            ``bad-depth``); the message says what is wrong.
    """

    def __init__(self, key: str, reason: str, detail: str):
        super().__init__(f"sample {key}: {detail}")
        self.key, self.reason = key, reason

    def __reduce__(self):  # pickled across loader workers with its fields
        return type(self), (self.key, self.reason, str(self).removeprefix(f"sample {self.key}: "))


@dataclass(frozen=True)
class ShardSet:
    """``urls``: the shards, in order; ``pairs``: how many samples they hold, when a manifest says."""

    urls: list[str]
    pairs: int | None


def read_manifest(folder: str | Path) -> dict:
    """A build folder's ``manifest.json``; raises :class:`ShardSpecError` when absent or malformed."""
    path = Path(folder) / MANIFEST
    if not path.is_file():
        raise ShardSpecError(f"{folder}: not a datagen build folder (no {MANIFEST}); give one, or shard files")
    try:
        manifest = json.loads(path.read_text())
        if not isinstance(manifest.get("splits"), dict):
            raise TypeError("'splits' is not an object")
    except (ValueError, TypeError, AttributeError) as e:
        raise ShardSpecError(f"{path}: not a datagen manifest ({type(e).__name__}: {e})") from e
    return manifest


def _split_shards(folder: Path, split: str) -> ShardSet:
    splits = read_manifest(folder)["splits"]
    if split not in splits:
        raise ShardSpecError(f"{folder / MANIFEST}: no {split!r} split (it has: {', '.join(sorted(splits)) or 'none'})")
    try:
        entry = splits[split]
        return ShardSet([str(folder / shard) for shard in entry["shards"]], entry.get("pairs"))
    except (KeyError, TypeError, AttributeError) as e:
        raise ShardSpecError(f"{folder / MANIFEST}: not a datagen manifest ({split!r} split: {e!r})") from e


def _one_spec(spec: str, split: str) -> ShardSet:
    import webdataset as wds  # here: it takes a second to import, and only shard readers need it

    path = Path(spec)
    if path.is_dir():
        return _split_shards(path, split)
    if spec.startswith(REMOTE_PREFIXES):
        return ShardSet(list(wds.shardlists.expand_urls(spec)), None)
    urls = list(wds.shardlists.expand_urls(spec)) if "{" in spec else sorted(glob.glob(spec))
    if not urls:
        raise ShardSpecError(f"{spec}: no shard file or build folder matches")
    missing = [u for u in urls if not Path(u).is_file()]
    if missing:
        raise ShardSpecError(f"{missing[0]}: no such shard file ({len(missing)} of {len(urls)} missing)")
    return ShardSet(urls, None)


def resolve_shards(spec: str | Path | Sequence[str | Path], split: str = "val") -> ShardSet:
    """The shards a spec names, and their pair count when every part comes from a manifest.

    ``spec`` is a datagen build folder (its manifest's ``split`` shards), a ``.tar`` file, a glob
    (``shards/val/*.tar``), a brace pattern (``val/scene-{000000..000003}.tar``), a ``pipe:``
    command or URL (opened by webdataset, not checked here), or a list of those.

    Raises:
        ShardSpecError: a folder that is not a build, a split it lacks, a pattern matching nothing,
            missing local files, no shards at all.
    """
    specs = [spec] if isinstance(spec, str | Path) else list(spec)
    parts = [_one_spec(str(s), split) for s in specs]
    urls = [u for part in parts for u in part.urls]
    if not urls:
        raise ShardSpecError(f"{', '.join(map(str, specs)) or 'no spec'}: the {split!r} split has no shards")
    counts = [part.pairs for part in parts]
    return ShardSet(urls, None if None in counts else sum(counts))


@dataclass
class ShardSample:
    """A decoded shard sample.

    Attributes:
        record: its :class:`~oetr.records.PairRecord` (validated).
        images: both ``(H_k, W_k, 3)`` uint8 RGB images, of the record's sizes.
        depths: both ``(Hd_k, Wd_k)`` float32 z-depths in scene units (0 = invalid), or ``None`` when
            the record is sparse or depth was not asked for.
    """

    record: PairRecord
    images: tuple[np.ndarray, np.ndarray]
    depths: tuple[np.ndarray, np.ndarray] | None


def decode_sample(sample: dict, depth: bool = True) -> ShardSample:
    """Raw tar entries (field name -> bytes, ``__key__``) -> :class:`ShardSample`.

    Raises:
        BadSampleError: a missing or invalid record, a missing, undecodable or wrongly sized image or
            (with ``depth``) depth map.
    """
    key = str(sample.get("__key__", "?"))
    try:
        record = PairRecord.from_json(sample[META_FIELD])
    except (KeyError, ValueError, TypeError) as e:
        raise BadSampleError(key, "bad-record", f"bad {META_FIELD} ({type(e).__name__}: {e})") from e
    images = []
    for field, size in zip(IMAGE_FIELDS, (record.size0, record.size1), strict=True):
        image = decode_image(sample.get(field) or None)
        if image is None or [image.shape[1], image.shape[0]] != list(size):
            raise BadSampleError(key, "bad-image", f"{field} is missing, undecodable or not {size[0]}x{size[1]}")
        images.append(image)
    depths = None
    if depth and record.gt == "dense" and all(f in sample for f in DEPTH_FIELDS):
        depths = tuple(_depth(key, sample, k, record) for k in (0, 1))
    return ShardSample(record, (images[0], images[1]), depths)


def _depth(key: str, sample: dict, k: int, record: PairRecord) -> np.ndarray:
    field = DEPTH_FIELDS[k]
    size, unit = (record.depth_size0, record.depth_unit0) if k == 0 else (record.depth_size1, record.depth_unit1)
    try:
        depth = np.load(io.BytesIO(sample[field]), allow_pickle=False)
    except (ValueError, EOFError, OSError) as e:
        raise BadSampleError(key, "bad-depth", f"{field} is not a readable .npy ({e})") from e
    if depth.ndim != 2 or size is None or [depth.shape[1], depth.shape[0]] != list(size):
        raise BadSampleError(key, "bad-depth", f"{field} has shape {depth.shape}, not the record's depth size {size}")
    return depth.astype(np.float32) * unit
