"""Builds written to an fsspec URL (``s3://bucket/prefix``, ``gs://...``): a local staging folder, mirrored.

The build runs exactly as a local one, into a staging folder (``--stage``, or a folder under
``~/.cache/oetr/stage`` named by the URL), so the bytes are those of a local build. Each finished
scene is then published: its shards first, each in one upload (a single PUT, or a multipart upload
completed at its end: an interrupted upload leaves no object under the shard's name), then its done
file; at the end ``pairs.jsonl``, and ``manifest.json`` last. A reader that sees a manifest sees
every shard it lists.

Resuming on another machine (an empty staging folder): the URL's configuration and its finished scenes'
done files are fetched, not their shards. The URL's objects are listed once; a shard that is not in the
staging folder is trusted when the URL holds it at the size its done file records (a shard is one
upload, whole or absent), and a scene whose shard is missing there or of another size is built again,
logged and published again (shards in the staging folder are checked by checksum, as locally). A staging
folder that holds another configuration than the URL's is stale, and emptied: the URL's build decides
whether a configuration is refused or, with ``--overwrite``, replaced (the URL's objects removed).

The build lock is the staging folder's (:mod:`datagen.build.lock`): object stores have no locks, so two
drivers on different machines writing the same URL are not prevented; their shards are the same
bytes (builds are deterministic), but do not run them at once.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from datagen.build.shards import remove_entries, write_atomic
from datagen.errors import BadInputError, logger
from oetr.data.object_store import missing_bucket, store_error

# "scheme://" other than file://, which is a local path (built in place, as today).
URL = re.compile(r"^(?!file://)[a-z][a-z0-9+.-]*://", re.IGNORECASE)
# Stores whose upload of a whole file is atomic; elsewhere a temporary name is uploaded and renamed.
ATOMIC_PUT = {"s3", "s3a", "gs", "gcs", "az", "abfs", "abfss"}


def is_url(out: str | Path) -> bool:
    """Whether ``out`` names a remote output (a URL with a scheme), not a local folder."""
    return isinstance(out, str) and bool(URL.match(out))


def local_path(out: str | Path) -> Path:
    """A local output folder; ``file://`` URLs are local paths."""
    return Path(str(out).removeprefix("file://")) if isinstance(out, str) else Path(out)


def default_stage(url: str) -> Path:
    """The staging folder of ``url`` when none is given: one per URL, under the user's cache."""
    cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
    return cache / "oetr" / "stage" / hashlib.sha256(url.encode()).hexdigest()[:16]


class RemoteOutput:
    """The objects under ``url``, named by paths relative to it (``train/x-000000.tar``).

    Made before anything is built, it checks that the store answers and holds the bucket. Every error of
    the store (denied, no credentials, no answer, including botocore's, which are not ``OSError``) is
    raised as an ``OSError`` whose ``filename`` is the object's URL (:func:`oetr.data.object_store.store_error`).
    """

    def __init__(self, url: str):
        try:
            import fsspec  # here: only remote outputs need it, and it is an optional extra
        except ImportError:
            raise BadInputError(url, "writing to a URL needs fsspec (pip install 'oetr[s3]')", "bad-output") from None
        try:
            self.fs, root = fsspec.core.url_to_fs(url)
        except (ImportError, ValueError) as e:  # a scheme whose package (s3fs, gcsfs) is absent, or unknown
            raise BadInputError(url, f"cannot write to this URL ({e})", "bad-output") from e
        self.url, self.root = url.rstrip("/"), root.rstrip("/")
        protocols = self.fs.protocol if isinstance(self.fs.protocol, tuple) else (self.fs.protocol,)
        self.atomic = bool(set(protocols) & ATOMIC_PUT)
        with self._store(""):
            try:
                self.fs.info(self.root.split("/", 1)[0])  # the bucket (or top folder): the store answers
            except FileNotFoundError:
                bucket = missing_bucket(self.fs, self.root)
                if bucket is not None:
                    raise FileNotFoundError(errno.ENOENT, f"no such bucket {bucket!r}; create it first", url) from None

    def _path(self, name: str) -> str:
        return f"{self.root}/{name}"

    @contextmanager
    def _store(self, name: str) -> Iterator[None]:
        """Raise the store's errors about ``name`` as ``OSError`` naming its URL (bugs pass as they are)."""
        try:
            yield
        except Exception as e:
            error = store_error(e, f"{self.url}/{name}" if name else self.url)
            if error is None or (isinstance(e, OSError) and e.filename is not None):  # a local file's error
                raise
            raise error from e

    def size(self, name: str) -> int | None:
        """The object's size in bytes, or ``None`` when there is none."""
        with self._store(name):
            try:
                return self.fs.info(self._path(name))["size"]
            except FileNotFoundError:
                return None

    def read_bytes(self, name: str) -> bytes | None:
        with self._store(name):
            try:
                return self.fs.cat_file(self._path(name))
            except FileNotFoundError:
                return None

    def put_atomic(self, local: Path, name: str) -> None:
        """Upload a file so that ``name`` appears whole or not at all."""
        with self._store(name):
            if self.atomic:
                self.fs.put_file(str(local), self._path(name))
            else:
                tmp = self._path(f"{name}.tmp")
                self.fs.put_file(str(local), tmp)
                self.fs.mv(tmp, self._path(name))

    def get(self, name: str, local: Path) -> None:
        local.parent.mkdir(parents=True, exist_ok=True)
        tmp = local.with_name(f".{local.name}.tmp")  # a killed download leaves no half file under the name
        with self._store(name):
            self.fs.get_file(self._path(name), str(tmp))
        os.replace(tmp, local)

    def object_sizes(self) -> dict[str, int]:
        """Every object under the URL (name -> size in bytes), in one listing (pages of a thousand on S3)."""
        with self._store(""):
            try:
                found = self.fs.find(self.root, detail=True)
            except FileNotFoundError:
                return {}
            finally:
                self.fs.invalidate_cache()  # the listing must not answer later questions (objects change)
        prefix = f"{self.root}/"
        return {p.removeprefix(prefix): int(info["size"]) for p, info in found.items() if p.startswith(prefix)}

    def remove(self, names: tuple[str, ...]) -> None:
        """Delete these objects and prefixes (an ``--overwrite`` of another configuration), the manifest
        first: no reader finds a manifest whose shards are being deleted."""
        for name in sorted(names, key=lambda n: n != "manifest.json"):
            with self._store(name):
                try:
                    self.fs.info(self._path(name))  # not exists(): it says False when the store does not answer
                except FileNotFoundError:
                    continue
                self.fs.rm(self._path(name), recursive=True)


def fetch_config(remote: RemoteOutput, stage: Path, owned: tuple[str, ...]) -> None:
    """Make the URL's ``build.json`` the staging folder's, so that a build with another configuration is
    refused (or, with ``--overwrite``, clears the URL) as it would be locally. A staging folder that holds
    another configuration than the URL's is stale (the URL was built again from elsewhere): its ``owned``
    files are removed first, so that none of its scenes can pass for the URL's."""
    data = remote.read_bytes("build.json")
    local = stage / "build.json"
    if data is None or (local.is_file() and _config(local.read_bytes()) == _config(data)):
        return
    if local.is_file():
        logger.warning("%s: the staging folder %s holds another build than the URL; emptied", remote.url, stage)
        remove_entries(stage, owned)
    write_atomic(local, data)


def _config(build_json: bytes) -> object:
    try:
        return json.loads(build_json).get("config")
    except (ValueError, AttributeError, RecursionError):
        return None  # unreadable: not the same configuration as any


def fetch_scenes(remote: RemoteOutput, stage: Path, scene_ids: list[str], published: dict[str, int]) -> None:
    """For each scene finished at the URL (``published``: its objects and their sizes) and not in ``stage``:
    fetch its done file only. Its shards stay at the URL: :func:`remote_damage` checks them by size when
    the build resumes. A done file that records no shard sizes (older builds) has its shards fetched
    first, to be checked as local ones."""
    for scene_id in scene_ids:
        done_name = f"scenes/{scene_id}.json"
        if (stage / done_name).is_file() or done_name not in published:
            continue
        data = remote.read_bytes(done_name)
        if data is None:
            continue
        try:
            done = json.loads(data)
            shards = done["stats"]["shards"]
        except (ValueError, KeyError, TypeError):
            logger.warning("scene %s: %s/%s is not a done file; building it again", scene_id, remote.url, done_name)
            continue
        if done.get("shard_digests") is None:
            for shard in shards:
                if shard in published:
                    remote.get(shard, stage / shard)
        (stage / done_name).parent.mkdir(parents=True, exist_ok=True)
        write_atomic(stage / done_name, data)  # last: a done file in the stage means its shards came first
        logger.info("scene %s: finished at %s", scene_id, remote.url)


def remote_damage(done: dict, damaged: dict[str, str], published: dict[str, int]) -> dict[str, str]:
    """What is wrong with a finished scene's shards when the build is published at a URL: ``damaged`` (the
    staging folder's check, :func:`datagen.build.shards.damaged_shards`) less the shards missing from the
    staging folder that the URL holds at the size the done file records (``published``: object -> size).
    Their bytes are not read: a shard is one upload, whole or absent, so its size tells a shard of
    another build or a cut copy. Such a shard the URL lacks is ``"missing-remote-shard"``, one of
    another size ``"remote-shard-size"``."""
    digests = done.get("shard_digests")
    left = {}
    for name, problem in damaged.items():
        if problem != "missing-shard" or digests is None:
            left[name] = problem
        elif name not in published:
            left[name] = "missing-remote-shard"
        elif published[name] != digests[name]["bytes"]:
            left[name] = "remote-shard-size"
    return left


def publish_scene(remote: RemoteOutput, stage: Path, scene_id: str, published: dict[str, int] | None = None) -> None:
    """Upload a finished scene: the shards the URL lacks or holds at another size, then its done file
    (unless the same bytes are there already: a scene published by an earlier run sends nothing).
    ``published`` (object -> size, listed this run) spares asking the store for each shard's size."""
    done_name = f"scenes/{scene_id}.json"
    local_done = (stage / done_name).read_bytes()
    done = json.loads(local_done)
    digests = done.get("shard_digests") or {}
    for shard in done["stats"]["shards"]:
        expected = digests.get(shard, {}).get("bytes")
        size = published.get(shard) if published is not None else remote.size(shard)
        if expected is None or size != expected:
            remote.put_atomic(stage / shard, shard)
    if remote.read_bytes(done_name) != local_done:
        remote.put_atomic(stage / done_name, done_name)
