"""Which of datagen's webdataset shards a spec names (:func:`resolve_shards`): a build folder, shard files,
patterns, URLs.

A build folder's ``manifest.json`` lists each split's shards under ``splits.<split>.shards`` (paths relative to
the folder) and their pair count under ``splits.<split>.pairs``. What the shards' samples decode to is
:mod:`oetr.data.shard_samples`.
"""

from __future__ import annotations

import glob
import json
import re
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from oetr.data.object_store import missing_bucket, store_error

MANIFEST = "manifest.json"
# Specs webdataset opens itself (commands and URLs): never globbed or checked on the local disk.
REMOTE_PREFIXES = ("pipe:", "http:", "https:")
# Any other "scheme://" is an fsspec URL: webdataset's own s3/gs openers need the aws/gsutil CLIs.
FSSPEC_URL = re.compile(r"^[a-z][a-z0-9+.-]*://", re.IGNORECASE)


class ShardSpecError(ValueError):
    """A shard spec that names no usable shards; the message names the file or pattern."""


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
