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
import logging
from collections import Counter
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from oetr.image_io import MAX_PIXELS, decode_image
from oetr.records import DEPTH_FIELDS, IMAGE_FIELDS, META_FIELD, PairRecord

logger = logging.getLogger("oetr")

MANIFEST = "manifest.json"
UNREADABLE_SHARD = "unreadable-shard"
# A reader that sees this many failures in a row, and not one good sample, stops: the shards are
# broken (or absent), and a training stream would otherwise resample them forever.
MAX_CONSECUTIVE_FAILURES = 256
LOG_FIRST, LOG_EVERY = 20, 1000  # skips logged one by one, then one in LOG_EVERY
# Specs webdataset opens itself (commands and URLs): never globbed or checked on the local disk.
DEPTH_DTYPES = (np.dtype(np.float16), np.dtype(np.float32))
REMOTE_PREFIXES = ("pipe:", "http:", "https:", "gs:", "s3:")


class ShardSpecError(ValueError):
    """A shard spec that names no usable shards; the message names the file or pattern."""


class ShardReadError(ValueError):
    """Shards that yield nothing usable: too many failures in a row and no good sample."""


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


def split_shards(folder: Path, split: str) -> ShardSet:
    """The shards of one split of a build folder (maybe none); raises :class:`ShardSpecError` for a bad manifest."""
    splits = read_manifest(folder)["splits"]
    if split not in splits:
        raise ShardSpecError(f"{folder / MANIFEST}: no {split!r} split (it has: {', '.join(sorted(splits)) or 'none'})")
    try:
        entry = splits[split]
        shards, pairs = entry["shards"], entry.get("pairs")
        if not isinstance(shards, list) or not all(_inside(shard) for shard in shards):
            raise TypeError("'shards' is not a list of paths inside the build folder")
        if pairs is not None and (isinstance(pairs, bool) or not isinstance(pairs, int) or pairs < 0):
            raise TypeError("'pairs' is not a count")
    except (KeyError, TypeError, AttributeError) as e:
        raise ShardSpecError(f"{folder / MANIFEST}: not a datagen manifest ({split!r} split: {e})") from e
    return ShardSet([str(folder / shard) for shard in shards], pairs)


def _inside(shard) -> bool:
    """A manifest's shard path: relative, without ``..`` (a manifest never points outside its folder)."""
    return isinstance(shard, str) and bool(shard) and not Path(shard).is_absolute() and ".." not in Path(shard).parts


def _one_spec(spec: str, split: str) -> ShardSet:
    import webdataset as wds  # here: it takes a second to import, and only shard readers need it

    path = Path(spec)
    if path.is_dir():
        return split_shards(path, split)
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


def decode_sample(sample: dict, depth: bool = True, max_pixels: int = MAX_PIXELS) -> ShardSample:
    """Raw tar entries (field name -> bytes, ``__key__``) -> :class:`ShardSample`; an image of more than
    ``max_pixels`` pixels (read from its header) counts as undecodable.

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
        image = decode_image(sample.get(field) or None, max_pixels=max_pixels)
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
    data = sample[field]
    try:
        buffer = io.BytesIO(data)
        # The header first: a hostile one may claim any shape, and loading would allocate it.
        version = np.lib.format.read_magic(buffer)
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, _, dtype = read_header(buffer)
        if shape != (size[1], size[0]) or dtype not in DEPTH_DTYPES:
            raise ValueError(f"holds {dtype} {shape}, not float16/float32 of the record's depth size {size}")
        depth = np.load(io.BytesIO(data), allow_pickle=False)
    except (ValueError, EOFError, OSError, TypeError) as e:
        raise BadSampleError(key, "bad-depth", f"{field} is not a readable depth map ({e})") from e
    with np.errstate(over="ignore", invalid="ignore"):
        depth = depth.astype(np.float32) * unit
    depth[~(depth > 0) | ~np.isfinite(depth)] = 0  # NaN, inf and negative values are invalid depth
    return depth


@dataclass(frozen=True)
class BrokenShard:
    """A shard that broke while being read (after the samples read before the break)."""

    url: str
    message: str


def raw_samples(urls: Iterable[str]) -> Iterator[dict | BrokenShard]:
    """The raw samples (field name -> bytes, ``__key__``) of each shard in turn, and a
    :class:`BrokenShard` for each shard that fails (a truncated tar, an I/O error, a failing ``pipe:``)."""
    import webdataset as wds

    for url in urls:
        try:
            yield from wds.tarfile_to_samples()([{"url": url}])
        except Exception as e:  # tar, gzip, I/O and subprocess errors alike mean "this shard is broken here"
            yield BrokenShard(url, f"{url}: unreadable shard ({type(e).__name__}: {e})")


class SkipLog:
    """What a reader skipped, counted by reason and logged (the first :data:`LOG_FIRST` one by one, then
    one in :data:`LOG_EVERY`, so that a broken stream cannot flood the log).

    :meth:`skip` raises :class:`ShardReadError` after ``max_consecutive`` failures in a row when no
    good sample has been read (:meth:`good`): a reader over broken shards stops with one clear error
    instead of spinning.
    """

    def __init__(self, what: str = "shards", max_consecutive: int = MAX_CONSECUTIVE_FAILURES):
        self.what, self.max_consecutive = what, max_consecutive
        self.counts: Counter[str] = Counter()
        self.read = 0
        self._in_a_row = 0

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def good(self) -> None:
        self.read += 1
        self._in_a_row = 0

    def skip(self, reason: str, message: str) -> None:
        self.counts[reason] += 1
        self._in_a_row += 1
        total = self.total
        if total <= LOG_FIRST or total % LOG_EVERY == 0:
            suffix = "" if total < LOG_FIRST else f" ({total} skipped so far; logging one in {LOG_EVERY})"
            logger.warning("skipped %s%s", message, suffix)
        if self._in_a_row >= self.max_consecutive and not self.read:
            raise ShardReadError(
                f"{self.what}: {self._in_a_row} failures in a row and not one usable sample "
                f"(skipped: {dict(self.counts)}; last: {message})"
            )


def decoded_samples(urls: Iterable[str], skips: SkipLog, depth: bool = True) -> Iterator[ShardSample]:
    """The usable samples of the shards, in order; bad samples and broken shards go to ``skips``."""
    for raw in raw_samples(urls):
        if isinstance(raw, BrokenShard):
            skips.skip(UNREADABLE_SHARD, raw.message)
            continue
        try:
            sample = decode_sample(raw, depth)
        except BadSampleError as e:
            skips.skip(e.reason, str(e))
            continue
        skips.good()
        yield sample
