"""Reading datagen's webdataset shards: which shards a spec names, and what a raw sample decodes to.

The one reader behind training, ``oetr evaluate``, the box report and ``datagen show``. The layout
of a sample and of its record is :mod:`oetr.data.records`; a build folder's ``manifest.json`` lists each
split's shards under ``splits.<split>.shards`` (paths relative to the folder) and their pair count
under ``splits.<split>.pairs``.

Over 300 lines because it holds two jobs, finding the shards a spec names and decoding a sample, which
are still to be split into two modules; every reader needs both.
"""

from __future__ import annotations

import glob
import io
import json
import logging
import re
from collections import Counter
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from oetr.data.images import MAX_PIXELS, decode_image
from oetr.data.object_store import missing_bucket, store_error
from oetr.data.records import DEPTH_FIELDS, IMAGE_FIELDS, META_FIELD, PairRecord

logger = logging.getLogger("oetr")

MANIFEST = "manifest.json"
UNREADABLE_SHARD = "unreadable-shard"
# A reader that sees this many failures in a row, and not one good sample, stops: the shards are
# broken (or absent), and a training stream would otherwise resample them forever.
MAX_CONSECUTIVE_FAILURES = 256
LOG_FIRST, LOG_EVERY = 20, 1000  # skips logged one by one, then one in LOG_EVERY
DEPTH_DTYPES = (np.dtype(np.float16), np.dtype(np.float32))
# Specs webdataset opens itself (commands and URLs): never globbed or checked on the local disk.
REMOTE_PREFIXES = ("pipe:", "http:", "https:")
# Any other "scheme://" is an fsspec URL: webdataset's own s3/gs openers need the aws/gsutil CLIs.
FSSPEC_URL = re.compile(r"^[a-z][a-z0-9+.-]*://", re.IGNORECASE)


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


def is_fsspec_url(spec: str | Path) -> bool:
    """Whether ``spec`` is a URL read through fsspec (``s3://...``), not a local path or a webdataset spec."""
    return isinstance(spec, str) and bool(FSSPEC_URL.match(spec)) and not spec.startswith(REMOTE_PREFIXES)


def url_filesystem(url: str):
    """``(filesystem, path)`` of an fsspec URL; one clear error when fsspec or the scheme's package is absent."""
    try:
        import fsspec  # here: only URL readers need it, and it is an optional extra
    except ImportError:
        raise ShardSpecError(f"{url}: reading URLs needs fsspec (pip install 'oetr[s3]')") from None
    try:
        return fsspec.core.url_to_fs(url)
    except (ImportError, ValueError) as e:  # a scheme whose package (s3fs, gcsfs) is absent, or unknown
        raise ShardSpecError(f"{url}: cannot open this URL ({e})") from e


@contextmanager
def reading(url: str) -> Iterator[None]:
    """Turn a store's error while reading ``url`` (access denied, no credentials, an endpoint that does
    not answer) into one :class:`ShardSpecError` naming it; ``FileNotFoundError`` and bugs pass."""
    try:
        yield
    except ShardSpecError:
        raise
    except Exception as e:
        error = store_error(e, url)
        if error is None or isinstance(error, FileNotFoundError):
            raise
        raise ShardSpecError(f"{url}: {error.strerror}") from e


def _url_is_file(fs, path: str, url: str) -> bool:
    """Whether ``path`` of ``fs`` (the URL ``url``) is a file; ``False`` when nothing is there (fsspec's
    ``isfile`` would also say ``False`` for a store that cannot be reached)."""
    with reading(url):
        try:
            return fs.info(path)["type"] == "file"
        except FileNotFoundError:
            return False


def is_build_folder(spec: str | Path) -> bool:
    """Whether ``spec`` names a build folder (a local folder, or a URL holding a ``manifest.json``) rather
    than shard files or patterns."""
    if not is_fsspec_url(spec):
        return Path(spec).is_dir()
    fs, path = url_filesystem(str(spec))
    if "{" in str(spec) or any(c in path for c in "*?[") or _url_is_file(fs, path, str(spec)):
        return False
    return _url_is_file(fs, f"{path.rstrip('/')}/{MANIFEST}", f"{str(spec).rstrip('/')}/{MANIFEST}")


def read_build_file(folder: str | Path, name: str) -> str:
    """The text of the file ``name`` of a build folder (local or a URL); raises ``FileNotFoundError``
    when it has none, and :class:`ShardSpecError` when the store refuses."""
    path = f"{str(folder).rstrip('/')}/{name}" if is_fsspec_url(folder) else Path(folder) / name
    return _read_text(path)


def read_manifest(folder: str | Path) -> dict:
    """A build folder's ``manifest.json`` (a local folder or an fsspec URL); raises :class:`ShardSpecError`
    when absent or malformed."""
    path = f"{str(folder).rstrip('/')}/{MANIFEST}" if is_fsspec_url(folder) else Path(folder) / MANIFEST
    try:
        text = read_build_file(folder, MANIFEST)
    except FileNotFoundError:
        message = f"{folder}: not a datagen build folder (no {MANIFEST}); give one, or shard files"
        raise ShardSpecError(message) from None
    try:
        manifest = json.loads(text)
        if not isinstance(manifest.get("splits"), dict):
            raise TypeError("'splits' is not an object")
    except (ValueError, TypeError, AttributeError) as e:
        raise ShardSpecError(f"{path}: not a datagen manifest ({type(e).__name__}: {e})") from e
    return manifest


def _read_text(path: str | Path) -> str:
    """A local file's or an fsspec URL's text; raises ``FileNotFoundError`` when it is not a file."""
    if isinstance(path, Path):
        if not path.is_file():
            raise FileNotFoundError(path)
        return path.read_text()
    fs, inner = url_filesystem(path)
    if not _url_is_file(fs, inner, path):
        raise FileNotFoundError(path)
    with reading(path):
        return fs.cat_file(inner).decode()


def split_shards(folder: Path | str, split: str) -> ShardSet:
    """The shards of one split of a build folder (maybe none); raises :class:`ShardSpecError` for a bad manifest."""
    splits = read_manifest(folder)["splits"]
    where = f"{str(folder).rstrip('/')}/{MANIFEST}"
    if split not in splits:
        raise ShardSpecError(f"{where}: no {split!r} split (it has: {', '.join(sorted(splits)) or 'none'})")
    try:
        entry = splits[split]
        shards, pairs = entry["shards"], entry.get("pairs")
        if not isinstance(shards, list) or not all(_inside(shard) for shard in shards):
            raise TypeError("'shards' is not a list of paths inside the build folder")
        if pairs is not None and (isinstance(pairs, bool) or not isinstance(pairs, int) or pairs < 0):
            raise TypeError("'pairs' is not a count")
    except (KeyError, TypeError, AttributeError) as e:
        raise ShardSpecError(f"{where}: not a datagen manifest ({split!r} split: {e})") from e
    if isinstance(folder, str) and is_fsspec_url(folder):
        return ShardSet([f"{folder.rstrip('/')}/{shard}" for shard in shards], pairs)
    return ShardSet([str(Path(folder) / shard) for shard in shards], pairs)


def _inside(shard) -> bool:
    """A manifest's shard path: relative, without ``..`` (a manifest never points outside its folder)."""
    return isinstance(shard, str) and bool(shard) and not Path(shard).is_absolute() and ".." not in Path(shard).parts


def _one_spec(spec: str, split: str) -> ShardSet:
    import webdataset as wds  # here: it takes a second to import, and only shard readers need it

    if is_fsspec_url(spec):
        return _url_spec(spec, split)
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


def _url_spec(spec: str, split: str) -> ShardSet:
    """An fsspec URL: a build folder (it holds a manifest), a brace pattern, a glob or one shard."""
    import webdataset as wds

    if is_build_folder(spec):
        return split_shards(spec, split)
    fs, path = url_filesystem(spec)
    scheme = spec.split("://", 1)[0]
    if "{" in spec:
        urls = list(wds.shardlists.expand_urls(spec))
    elif any(c in path for c in "*?["):
        with reading(spec):
            try:
                urls = [f"{scheme}://{p}" for p in sorted(fs.glob(path))]
            except FileNotFoundError:
                urls = []
    else:
        urls = [spec]
    missing = [u for u in urls if not _url_is_file(fs, url_filesystem(u)[1], u)]
    bucket = missing_bucket(fs, path) if len(missing) == len(urls) else None  # nothing: is the bucket there?
    if bucket is not None:
        raise ShardSpecError(f"{spec}: no such bucket {bucket!r}")
    if not urls:
        raise ShardSpecError(f"{spec}: no shard file or build folder matches")
    if missing:
        count = f"{len(missing)} of {len(urls)} missing"
        raise ShardSpecError(f"{missing[0]}: no such shard file or build folder ({count})")
    return ShardSet(urls, None)


def resolve_shards(spec: str | Path | Sequence[str | Path], split: str = "val") -> ShardSet:
    """The shards a spec names, and their pair count when every part comes from a manifest.

    ``spec`` is a datagen build folder (its manifest's ``split`` shards), a ``.tar`` file, a glob
    (``shards/val/*.tar``), a brace pattern (``val/scene-{000000..000003}.tar``), a ``pipe:``
    command or ``http(s):`` URL (opened by webdataset, not checked here), an fsspec URL of any of the
    first four (``s3://bucket/build``, ``s3://bucket/build/val/*.tar``), or a list of those.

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
