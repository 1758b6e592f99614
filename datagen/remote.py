"""Builds written to an fsspec URL (``s3://bucket/prefix``, ``gs://...``): a local staging folder, mirrored.

The build runs exactly as a local one, into a staging folder (``--stage``, or a folder under
``~/.cache/oetr/stage`` named by the URL), so the bytes are those of a local build. Each finished
scene is then published: its shards first, each in one upload (a single PUT, or a multipart upload
completed at its end: an interrupted upload leaves no object under the shard's name), then its done
file; at the end ``pairs.jsonl``, and ``manifest.json`` last. A reader that sees a manifest sees
every shard it lists.

Resuming on another machine (an empty staging folder): the configuration and the finished scenes'
done files and shards are fetched from the URL first, and the build then resumes from the staging
folder as a local build does (checksums checked, damaged scenes built again and published again).

The build lock is the staging folder's (:mod:`datagen.lock`): object stores have no locks, so two
drivers on different machines writing the same URL are not prevented; their shards are the same
bytes (builds are deterministic), but do not run them at once.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from pathlib import Path

from datagen.errors import BadInputError, logger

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
    """The objects under ``url``, named by paths relative to it (``train/x-000000.tar``)."""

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

    def _path(self, name: str) -> str:
        return f"{self.root}/{name}"

    def size(self, name: str) -> int | None:
        """The object's size in bytes, or ``None`` when there is none."""
        try:
            return self.fs.info(self._path(name))["size"]
        except FileNotFoundError:
            return None

    def read_bytes(self, name: str) -> bytes | None:
        try:
            return self.fs.cat_file(self._path(name))
        except FileNotFoundError:
            return None

    def put_atomic(self, local: Path, name: str) -> None:
        """Upload a file so that ``name`` appears whole or not at all."""
        if self.atomic:
            self.fs.put_file(str(local), self._path(name))
        else:
            tmp = self._path(f"{name}.tmp")
            self.fs.put_file(str(local), tmp)
            self.fs.mv(tmp, self._path(name))

    def get(self, name: str, local: Path) -> None:
        local.parent.mkdir(parents=True, exist_ok=True)
        tmp = local.with_name(f".{local.name}.tmp")  # a killed download leaves no half file under the name
        self.fs.get_file(self._path(name), str(tmp))
        os.replace(tmp, local)

    def remove(self, names: tuple[str, ...]) -> None:
        """Delete these objects and prefixes (an ``--overwrite`` of another configuration)."""
        for name in names:
            if self.fs.exists(self._path(name)):
                self.fs.rm(self._path(name), recursive=True)


def fetch_config(remote: RemoteOutput, stage: Path) -> None:
    """Copy the URL's ``build.json`` into a staging folder that has none, so that a build with another
    configuration is refused (or, with ``--overwrite``, clears the URL) as it would be locally."""
    if not (stage / "build.json").is_file() and remote.size("build.json") is not None:
        remote.get("build.json", stage / "build.json")


def fetch_scenes(remote: RemoteOutput, stage: Path, scene_ids: list[str]) -> None:
    """For each scene finished at the URL and not in ``stage``: fetch its shards, then its done file
    (the resumed build checks them like local ones, and builds a damaged scene again)."""
    for scene_id in scene_ids:
        done_name = f"scenes/{scene_id}.json"
        if (stage / done_name).is_file() or remote.size(done_name) is None:
            continue
        done = json.loads(remote.read_bytes(done_name))
        for shard in done["stats"]["shards"]:
            if remote.size(shard) is not None:
                remote.get(shard, stage / shard)
        remote.get(done_name, stage / done_name)  # last: a done file in the stage means its shards came first
        logger.info("scene %s: fetched from %s", scene_id, remote.url)


def publish_scene(remote: RemoteOutput, stage: Path, scene_id: str) -> None:
    """Upload a finished scene: the shards the URL lacks or holds at another size, then its done file
    (unless the same bytes are there already: a scene published by an earlier run sends nothing)."""
    done_name = f"scenes/{scene_id}.json"
    local_done = (stage / done_name).read_bytes()
    done = json.loads(local_done)
    digests = done.get("shard_digests") or {}
    for shard in done["stats"]["shards"]:
        expected = digests.get(shard, {}).get("bytes")
        if expected is None or remote.size(shard) != expected:
            remote.put_atomic(stage / shard, shard)
    if remote.read_bytes(done_name) != local_done:
        remote.put_atomic(stage / done_name, done_name)
