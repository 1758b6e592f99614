"""Real ``datagen build`` processes for the safety and load tests: start one, find every process it
started (by a mark in their environment, which every descendant inherits), compare outputs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import uuid
from pathlib import Path

MARK = "OETR_BUILD_TEST_MARK"
PAIRS = 8  # pairs per scene of the small builds


def small_scenes(root: Path, seed: int) -> Path:
    """Four synthetic scenes of six views at 160 px: small enough to build many times in a test."""
    from datagen.synth.generate import SynthSettings, write_synthetic

    write_synthetic(
        root, SynthSettings(scenes=4, views=6, seed=seed, long_side=160, points_per_view=200), progress=False
    )
    return root


def small_config(root: Path):
    """The :class:`~datagen.build.run.BuildSettings` of a small build of ``root`` (:data:`PAIRS` per scene)."""
    from datagen.build.run import BuildSettings

    return BuildSettings(source="synthetic", root=str(root), pairs_per_scene=PAIRS)


def start_build(root: Path, out: Path, *flags: str, **popen) -> tuple[subprocess.Popen, str]:
    """``python -m datagen.cli.main -q build`` of the synthetic ``root`` into ``out``; returns the process
    and the mark carried by it and all its descendants."""
    mark = uuid.uuid4().hex
    command = [sys.executable, "-m", "datagen.cli.main", "-q", "build", "--source", "synthetic", "--root", str(root)]
    popen = {"stdout": subprocess.DEVNULL, "stderr": subprocess.PIPE, "text": True, **popen}
    process = subprocess.Popen([*command, "--out", str(out), *flags], env={**os.environ, MARK: mark}, **popen)
    return process, mark


def _stat_fields(pid: int) -> list[str]:
    """``/proc/<pid>/stat`` after the command name: state, ppid, ..."""
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()


def processes_with(mark: str) -> list[int]:
    """Live (not zombie) processes carrying ``mark``: what ``ps e`` would show."""
    needle = f"{MARK}={mark}".encode()
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            if needle in (entry / "environ").read_bytes().split(b"\0") and _stat_fields(int(entry.name))[0] != "Z":
                found.append(int(entry.name))
        except OSError:  # gone meanwhile
            continue
    return found


def children_of(pid: int, mark: str) -> list[int]:
    found = []
    for child in processes_with(mark):
        try:
            if int(_stat_fields(child)[1]) == pid:
                found.append(child)
        except OSError:
            continue
    return found


def wait_until_gone(mark: str, seconds: float = 10.0) -> list[int]:
    """Wait up to ``seconds`` for every process carrying ``mark`` to end; the ones left."""
    deadline = time.monotonic() + seconds
    while (left := processes_with(mark)) and time.monotonic() < deadline:
        time.sleep(0.05)
    return left


def snapshot(out: Path) -> dict[str, tuple[int, int]]:
    """Every file under ``out``: relative path -> (size, mtime in ns)."""
    return {
        str(p.relative_to(out)): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(out.rglob("*")) if p.is_file()
    }


def output_differences(out: Path, reference: Path) -> list[str]:
    """What differs between two builds' ``pairs.jsonl`` and shards (empty: byte-identical)."""
    problems = []
    if (out / "pairs.jsonl").read_bytes() != (reference / "pairs.jsonl").read_bytes():
        problems.append("pairs.jsonl")
    for split in ("train", "val"):
        names = sorted(p.name for p in (reference / split).glob("*.tar"))
        if sorted(p.name for p in (out / split).glob("*.tar")) != names:
            problems.append(f"{split}/ shard names")
        for name in names:
            shard = out / split / name
            if not shard.is_file() or shard.read_bytes() != (reference / split / name).read_bytes():
                problems.append(f"{split}/{name}")
    return problems


def manifest_without_timings(out: Path) -> dict:
    """``out/manifest.json`` less each scene's seconds: what two builds of the same configuration share."""
    manifest = json.loads((out / "manifest.json").read_text())
    for stats in manifest["scenes"].values():
        stats.pop("seconds")
    return manifest


def assert_same_build(out: Path, reference: Path) -> None:
    """``out`` holds the build of ``reference``: the same bytes, the same manifest but for timings, no work left."""
    assert output_differences(out, reference) == []
    assert manifest_without_timings(out) == manifest_without_timings(reference)
    assert not (out / ".work").exists() or not any((out / ".work").iterdir())
