"""Writing a scene's pairs to webdataset shards, and the per-scene "done" files a build resumes from.

Layout of a build folder ``OUT``::

    build.json              the exact configuration (a different one is refused without --overwrite)
    train/<scene>-000000.tar, val/...   webdataset shards, one series per scene
    scenes/<scene>.json     a finished scene: its statistics, pair records and shard checksums (written last)
    .lock                   held by the build in progress (``datagen.build.lock``)
    pairs.jsonl             every record, one a line, in scene order (assembled at the end)
    manifest.json           shards per split, counts, per-scene stats, config, seed, version

A scene's shards are written under ``.work/<scene>/`` with temporary names, renamed when complete,
moved into the split folder, and only then is ``scenes/<scene>.json`` written: a scene without it
is rebuilt from scratch (deterministically, so the result is the same). The done file records each
shard's size and SHA-256; a resumed build checks them, and a scene whose shard is missing, truncated
or changed is rebuilt (done files written before checksums were recorded: each shard must be there
and read through as a complete tar archive).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import shutil
import tarfile
from dataclasses import asdict
from pathlib import Path

import numpy as np
import webdataset as wds

from datagen.errors import naming
from oetr.data.records import META_FIELD, PairRecord
from oetr.utils.files import replace_atomically

WORK_DIR = ".work"
SCENES_DIR = "scenes"


def write_atomic(path: Path, data: str | bytes) -> None:
    """Write ``data`` (text as UTF-8) so that a reader never sees half a file and a full disk or Ctrl-C leaves the
    old file (:func:`oetr.utils.files.replace_atomically`; its errors name ``path``)."""
    replace_atomically(path, lambda f: f.write(data.encode() if isinstance(data, str) else data))


def remove_entries(folder: Path, names) -> None:
    """Remove the files and folders ``folder/<name>`` of ``names`` that exist."""
    for name in names:
        path = folder / name
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()


def file_digest(path: Path) -> dict:
    """``{"bytes": size, "sha256": hex digest}`` of a file."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return {"bytes": path.stat().st_size, "sha256": digest.hexdigest()}


def npy_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=False)
    return buffer.getvalue()


class SceneShardWriter:
    """Writes one scene's samples into shards of at most ``shard_size`` samples.

    Use as a context manager; ``close()`` renames the finished shards into ``out/<split>/`` and
    returns their paths relative to ``out``; ``digests`` then maps each path to its size and SHA-256.
    Tar headers carry a fixed mtime and owner, so equal samples give byte-identical shards.
    """

    def __init__(self, out: Path, split: str, scene_id: str, shard_size: int):
        self.out, self.split, self.scene_id, self.shard_size = out, split, scene_id, shard_size
        self.work = out / WORK_DIR / scene_id
        shutil.rmtree(self.work, ignore_errors=True)
        self.work.mkdir(parents=True)
        self.finished: list[Path] = []
        self.digests: dict[str, dict] = {}
        self._writer: wds.TarWriter | None = None
        self._tmp: Path | None = None
        self._count = 0

    def _name(self, index: int) -> str:
        return f"{self.scene_id}-{index:06d}.tar"

    def _open(self) -> None:
        self._tmp = self.work / f"{self._name(len(self.finished))}.tmp"
        self._writer = wds.TarWriter(str(self._tmp), encoder=False, mtime=0, user="oetr", group="oetr")
        self._count = 0

    def _seal(self) -> None:
        with naming(self._tmp):
            self._writer.close()
        final = self._tmp.with_suffix("")  # drop ".tmp"
        os.replace(self._tmp, final)
        self.finished.append(final)
        self._writer = self._tmp = None

    def write(self, record: PairRecord, files: dict[str, bytes]) -> None:
        """Add one sample: the record as ``meta.json`` plus ``files`` (field name -> bytes)."""
        if self._writer is None:
            self._open()
        with naming(self._tmp):
            self._writer.write({"__key__": record.key, META_FIELD: record.to_json().encode(), **files})
        self._count += 1
        if self._count >= self.shard_size:
            self._seal()

    def close(self) -> list[str]:
        if self._writer is not None:
            self._seal()
        dest = self.out / self.split
        dest.mkdir(parents=True, exist_ok=True)
        moved = []
        for shard in self.finished:
            self.digests[f"{self.split}/{shard.name}"] = file_digest(shard)
            os.replace(shard, dest / shard.name)
            moved.append(f"{self.split}/{shard.name}")
        shutil.rmtree(self.work, ignore_errors=True)
        return moved

    def abort(self) -> None:
        """Drop the unfinished shard. Closing it can fail again (the full disk that stopped the scene makes its
        flush fail too): the file goes anyway, and the first error, which names it, is the one to report."""
        if self._writer is not None:
            with contextlib.suppress(OSError):
                self._writer.close()
        shutil.rmtree(self.work, ignore_errors=True)

    def __enter__(self) -> SceneShardWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()


def scene_done_path(out: Path, scene_id: str) -> Path:
    return out / SCENES_DIR / f"{scene_id}.json"


def write_scene_done(out: Path, scene_id: str, stats: dict, records: list[PairRecord], digests: dict) -> None:
    """Mark the scene finished: its statistics, records and shard ``digests`` (path -> size, SHA-256)."""
    (out / SCENES_DIR).mkdir(parents=True, exist_ok=True)
    payload = {"stats": stats, "records": [asdict(r) for r in records], "shard_digests": digests}
    write_atomic(scene_done_path(out, scene_id), json.dumps(payload))


def read_scene_done(out: Path, scene_id: str) -> dict | None:
    """The finished scene's ``{"stats", "records"}``, or ``None`` when it is not finished."""
    path = scene_done_path(out, scene_id)
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:
        return None  # cannot happen with atomic writes, but a hand-edited file is rebuilt, not trusted


def damaged_shards(out: Path, done: dict) -> dict[str, str]:
    """The shards of a finished scene that are not as its done file recorded: path -> what is wrong
    (``"missing-shard"``, ``"shard-size"``, ``"shard-checksum"``; ``"bad-shard"`` for an old done file's
    shard that is not a complete tar archive)."""
    digests = done.get("shard_digests")
    damaged = {}
    for name in done["stats"]["shards"]:
        path = out / name
        if not path.is_file():
            damaged[name] = "missing-shard"
        elif digests is None:
            if not _complete_tar(path):
                damaged[name] = "bad-shard"
        elif path.stat().st_size != digests[name]["bytes"]:
            damaged[name] = "shard-size"
        elif file_digest(path)["sha256"] != digests[name]["sha256"]:
            damaged[name] = "shard-checksum"
    return damaged


def _complete_tar(path: Path) -> bool:
    """Whether every member of the tar archive reads through to its end."""
    try:
        with tarfile.open(path) as tar:
            for member in tar:
                if member.isfile():
                    tar.extractfile(member).read()
    except (tarfile.TarError, OSError, EOFError):
        return False
    return True
