"""Reading datagen's webdataset shards: their raw samples shard by shard, a broken shard reported rather than
raised (:func:`raw_samples`, :func:`readable_samples`), what a raw sample decodes to (:func:`decode_sample`),
and the log of what a reader skips (:class:`SkipLog`).

The one reader behind training, ``oetr evaluate``, the box report and ``datagen show``/``stats``. The layout
of a sample and of its record is :mod:`oetr.data.records`; which shards a spec names, :mod:`oetr.data.shard_specs`.
"""

from __future__ import annotations

import io
import logging
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np

from oetr.data.images import MAX_PIXELS, decode_image, header_size
from oetr.data.record_checks import DEPTH_GT_KINDS
from oetr.data.records import DEPTH_FIELDS, IMAGE_FIELDS, META_FIELD, PairRecord
from oetr.data.shard_specs import is_fsspec_url, url_filesystem

logger = logging.getLogger("oetr")

UNREADABLE_SHARD = "unreadable-shard"
# A reader that sees this many failures in a row, and not one good sample, stops: the shards are
# broken (or absent), and a training stream would otherwise resample them forever.
MAX_CONSECUTIVE_FAILURES = 256
LOG_FIRST, LOG_EVERY = 20, 1000  # skips logged one by one, then one in LOG_EVERY
DEPTH_DTYPES = (np.dtype(np.float16), np.dtype(np.float32))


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


@dataclass
class ShardSample:
    """A decoded shard sample.

    Attributes:
        record: its :class:`~oetr.data.records.PairRecord` (validated).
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
    key, record = sample_key(sample), sample_record(sample)
    images = decode_images(key, record, encoded_images(sample, record, max_pixels), max_pixels)
    depths = None
    if depth and record.gt in DEPTH_GT_KINDS and all(f in sample for f in DEPTH_FIELDS):
        depths = tuple(_depth(key, sample, k, record) for k in (0, 1))
    return ShardSample(record, images, depths)


def sample_key(sample: dict) -> str:
    """The key of a raw sample (its tar entries' common name), ``"?"`` when it has none."""
    return str(sample.get("__key__", "?"))


def sample_record(sample: dict) -> PairRecord:
    """The validated record of a raw sample.

    Raises:
        BadSampleError: a missing or invalid record (``bad-record``).
    """
    try:
        return PairRecord.from_json(sample[META_FIELD])
    except (KeyError, ValueError, TypeError) as e:
        raise BadSampleError(sample_key(sample), "bad-record", f"bad {META_FIELD} ({type(e).__name__}: {e})") from e


def encoded_images(sample: dict, record: PairRecord, max_pixels: int = MAX_PIXELS) -> tuple[bytes, bytes]:
    """Both images of a raw sample, still encoded, checked from their headers only (nothing decoded):
    present, of the record's sizes and of at most ``max_pixels`` pixels.

    Raises:
        BadSampleError: an image that fails a check (``bad-image``).
    """
    encoded = []
    for field, size in zip(IMAGE_FIELDS, (record.size0, record.size1), strict=True):
        data = sample.get(field) or None
        header = header_size(data) if data is not None else None
        if header is None or header[0] * header[1] > max_pixels or list(header) != list(size):
            raise _bad_image(sample_key(sample), field, size)
        encoded.append(data)
    return encoded[0], encoded[1]


def decode_images(
    key: str, record: PairRecord, encoded: tuple[bytes, bytes], max_pixels: int = MAX_PIXELS
) -> tuple[np.ndarray, np.ndarray]:
    """The :func:`encoded_images` of sample ``key`` (of ``record``) decoded: ``(H_k, W_k, 3)`` uint8 RGB.

    Raises:
        BadSampleError: an image that does not decode to the record's size after all (``bad-image``).
    """
    images = []
    for field, size, data in zip(IMAGE_FIELDS, (record.size0, record.size1), encoded, strict=True):
        image = decode_image(data, max_pixels=max_pixels)
        if image is None or [image.shape[1], image.shape[0]] != list(size):
            raise _bad_image(key, field, size)
        images.append(image)
    return images[0], images[1]


def _bad_image(key: str, field: str, size) -> BadSampleError:
    return BadSampleError(key, "bad-image", f"{field} is missing, undecodable or not {size[0]}x{size[1]}")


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
            if is_fsspec_url(url):
                yield from _fsspec_samples(url)
            else:
                yield from wds.tarfile_to_samples()([{"url": url}])
        except Exception as e:  # tar, gzip, I/O and subprocess errors alike mean "this shard is broken here"
            yield BrokenShard(url, f"{url}: unreadable shard ({type(e).__name__}: {e})")


def _fsspec_samples(url: str) -> Iterator[dict]:
    """The raw samples of one shard opened through fsspec, streamed by webdataset's tar reader."""
    from webdataset.tariterators import group_by_keys, tar_file_expander

    fs, path = url_filesystem(url)
    with fs.open(path, "rb") as stream:
        yield from group_by_keys(tar_file_expander([{"url": url, "stream": stream}]))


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


def readable_samples(urls: Iterable[str], skips: SkipLog) -> Iterator[dict]:
    """The raw samples of the shards, in order; a broken shard goes to ``skips`` (:data:`UNREADABLE_SHARD`).
    Which samples are good the caller tells ``skips`` (:meth:`SkipLog.good`)."""
    for raw in raw_samples(urls):
        if isinstance(raw, BrokenShard):
            skips.skip(UNREADABLE_SHARD, raw.message)
            continue
        yield raw


def decoded_samples(urls: Iterable[str], skips: SkipLog, depth: bool = True) -> Iterator[ShardSample]:
    """The usable samples of the shards, in order; bad samples and broken shards go to ``skips``."""
    for raw in readable_samples(urls, skips):
        try:
            sample = decode_sample(raw, depth)
        except BadSampleError as e:
            skips.skip(e.reason, str(e))
            continue
        skips.good()
        yield sample
