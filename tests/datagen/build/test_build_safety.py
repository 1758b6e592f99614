"""A build is process-safe: killed at any moment it leaves no process behind; one build per folder;
damaged shards are rebuilt on resume; a refused file operation, Ctrl-C, SIGTERM or a garbage build.json is
one line; one bad image in a scene_info file costs its view, not the scene."""

from __future__ import annotations

import errno
import json
import logging
import os
import shutil
import signal
import subprocess
import time

import numpy as np
import pytest
import webdataset as wds
from build_processes import (
    PAIRS,
    children_of,
    output_differences,
    small_config,
    small_scenes,
    snapshot,
    start_build,
    wait_until_gone,
)
from source_layouts import SCENE, _glue_factory_layout

from datagen.build.lock import BuildLock
from datagen.build.run import run_build
from datagen.build.shards import scene_done_path
from datagen.cli.main import main
from datagen.sources import open_source
from oetr.utils import folder_lock


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return small_scenes(tmp_path_factory.mktemp("safety_src"), seed=3)


@pytest.fixture(scope="module")
def reference(dataset, tmp_path_factory):
    """An uninterrupted build, in this process."""
    out = tmp_path_factory.mktemp("safety_ref")
    run_build(small_config(dataset), out, progress=False)
    return out


def _cli_args(dataset, out, *flags) -> list[str]:
    return ["-q", "build", "--source", "synthetic", "--root", str(dataset), "--out", str(out), *flags]


def _one_line(capsys) -> str:
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    return lines[0]


@pytest.mark.parametrize("after", [0.0, 3.0])
def test_sigkill_while_workers_start_up_leaves_no_process_and_no_writes(dataset, tmp_path, after):
    out = tmp_path / "out"
    # No pipe to wait on: a surviving worker would hold it open.
    flags = ("--workers", "2", "--pairs-per-scene", str(PAIRS))
    build, mark = start_build(dataset, out, *flags, stderr=subprocess.DEVNULL)
    while len(children_of(build.pid, mark)) < 2 and build.poll() is None:
        time.sleep(0.005)
    # At once (the workers have just been started) or a few seconds later (they are importing the
    # build code, or have just reached their first scene).
    time.sleep(after)
    build.kill()
    build.wait()
    assert build.returncode == -signal.SIGKILL
    at_kill = snapshot(out)
    assert wait_until_gone(mark) == [], "processes of the killed build are still running"
    assert snapshot(out) == at_kill, "files were written after the build was killed"


@pytest.mark.parametrize(("signum", "status"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)], ids=["INT", "TERM"])
def test_interrupt_is_one_line_keeps_finished_scenes_and_stops_every_process(
    dataset, reference, tmp_path, signum, status
):
    """Ctrl-C, and SIGTERM alike (``kill``, a scheduler, a container stop): no worker's traceback, no
    native stack dump of pycolmap's signal handlers."""
    out = tmp_path / "out"
    # Its own session, so that the signal goes to the whole group, as Ctrl-C in a terminal does.
    build, mark = start_build(dataset, out, "--workers", "2", "--pairs-per-scene", str(PAIRS), start_new_session=True)
    while not list((out / "scenes").glob("*.json")) and build.poll() is None:
        time.sleep(0.005)
    finished = {p.name for p in (out / "scenes").glob("*.json")}
    os.killpg(build.pid, signum)
    _, err = build.communicate()
    if build.returncode == 0:
        pytest.skip("the build finished before the interrupt reached it")
    assert build.returncode == status, err
    assert err.strip().splitlines() == [
        "error: interrupted; finished scenes are kept, run the same command again to resume"
    ]
    assert wait_until_gone(mark) == []
    assert finished <= {p.name for p in (out / "scenes").glob("*.json")}
    run_build(small_config(dataset), out, progress=False)  # the lock went with the build
    assert output_differences(out, reference) == []


def test_a_second_build_into_a_folder_being_built_is_one_line_naming_the_holder(dataset, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    with BuildLock(out):
        assert main(_cli_args(dataset, out)) == 2
        line = _one_line(capsys)
        assert line.startswith(f"error: {out} is being built by pid {os.getpid()} on ")
        assert "(since " in line
        assert not (out / "scenes").exists()
    assert main(_cli_args(dataset, out, "--pairs-per-scene", str(PAIRS))) == 0


@pytest.mark.parametrize(
    ("content", "problem"),
    [
        (b"", "not JSON"),
        (b'{"config": {"seed": 0', "not JSON"),  # cut short
        (b"\xff\xfe\x00garbage", "not JSON"),
        (b"[" * 100_000, "nested too deeply"),
        (b'{"config": [1, 2]}', "no 'config' object"),
        (b"42", "no 'config' object"),
    ],
)
def test_a_garbage_build_file_is_one_line_naming_it(dataset, tmp_path, capsys, content, problem):
    out = tmp_path / "out"
    out.mkdir()
    (out / "build.json").write_bytes(content)
    assert main(_cli_args(dataset, out)) == 2
    line = _one_line(capsys)
    assert line.startswith(f"error: {out / 'build.json'}: not a build's configuration file ({problem}")
    assert line.endswith("pass --overwrite to replace the build, or another --out")
    assert (out / "build.json").read_bytes() == content and not (out / "scenes").exists()


def test_overwrite_replaces_a_garbage_build_file(dataset, reference, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "build.json").write_bytes(b"garbage")
    run_build(small_config(dataset), out, progress=False, overwrite=True)
    assert output_differences(out, reference) == []


def test_resume_rebuilds_missing_truncated_and_changed_shards(dataset, reference, tmp_path, caplog):
    out = tmp_path / "out"
    shutil.copytree(reference, out)
    shards = sorted((out / "train").glob("*.tar")) + sorted((out / "val").glob("*.tar"))
    shards[0].unlink()
    shards[1].write_bytes(shards[1].read_bytes()[:1000])
    data = bytearray(shards[2].read_bytes())
    data[len(data) // 2] ^= 0xFF
    shards[2].write_bytes(bytes(data))
    untouched = shards[3].stat().st_mtime_ns
    with caplog.at_level(logging.WARNING, logger="datagen"):
        manifest = run_build(small_config(dataset), out, progress=False)
    problems = ["missing-shard", "shard-size", "shard-checksum"]
    expected = {s.name.split("-")[0]: {f"{s.parent.name}/{s.name}": p} for s, p in zip(shards, problems, strict=False)}
    assert manifest["rebuilt_scenes"] == expected
    assert all(p in caplog.text for p in problems) and "building it again" in caplog.text
    assert output_differences(out, reference) == []
    assert shards[3].stat().st_mtime_ns == untouched


def test_the_summary_names_rebuilt_scenes(capsys):
    from datagen.report.tables import print_build_summary

    manifest = {"scenes": {}, "excluded_scenes": [], "skipped_scenes": {}, "strata": {"[1,2)": 0}, "config": {}}
    print_build_summary({**manifest, "rebuilt_scenes": {"s1": {"train/s1-000000.tar": "missing"}}})
    assert "rebuilt (a shard was missing or damaged): s1 (train/s1-000000.tar: missing)" in capsys.readouterr().out


def test_done_files_without_checksums_are_checked_as_complete_tar_archives(dataset, reference, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(reference, out)
    for done in (out / "scenes").glob("*.json"):  # as a build before checksums wrote them
        payload = json.loads(done.read_text())
        del payload["shard_digests"]
        done.write_text(json.dumps(payload))
    shard = sorted((out / "train").glob("*.tar"))[0]
    shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    manifest = run_build(small_config(dataset), out, progress=False)
    assert manifest["rebuilt_scenes"] == {shard.name.split("-")[0]: {f"train/{shard.name}": "bad-shard"}}
    assert output_differences(out, reference) == []


def test_full_disk_is_one_line_naming_the_file_and_a_resume_recovers(dataset, reference, tmp_path, capsys, monkeypatch):
    out = tmp_path / "out"
    real_write = wds.TarWriter.write
    written = []

    def write_until_the_disk_is_full(self, sample):
        if len(written) == PAIRS + 3:  # past the first scene: disk full in the middle of a shard
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # as a write() raises it: no file name
        written.append(sample["__key__"])
        return real_write(self, sample)

    monkeypatch.setattr(wds.TarWriter, "write", write_until_the_disk_is_full)
    assert main(_cli_args(dataset, out, "--pairs-per-scene", str(PAIRS))) == 2
    line = _one_line(capsys)
    assert line.startswith(f"error: {out}/.work/") and line.endswith(": No space left on device (ENOSPC)")
    assert scene_done_path(out, written[0].split("__")[0]).is_file(), "the finished scene was lost"
    monkeypatch.undo()
    assert main(_cli_args(dataset, out, "--pairs-per-scene", str(PAIRS))) == 0
    assert output_differences(out, reference) == []


def test_a_full_disk_that_also_fails_the_shards_close_still_names_the_shard(dataset, tmp_path, capsys, monkeypatch):
    # A real full disk fails the write and then the flush of closing the aborted shard, both without a file name.
    out = tmp_path / "out"

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(wds.TarWriter, "write", full)
    monkeypatch.setattr(wds.TarWriter, "close", full)
    assert main(_cli_args(dataset, out, "--pairs-per-scene", str(PAIRS))) == 2
    line = _one_line(capsys)
    assert line.startswith(f"error: {out}/.work/") and line.endswith(".tar.tmp: No space left on device (ENOSPC)")


def test_read_only_output_folder_is_one_line(dataset, tmp_path, capsys, monkeypatch):
    # Root ignores chmod 0o555, so the kernel's answer for a read-only folder is injected: EROFS from
    # opening the lock file, the first file a build creates.
    real_open = os.open

    def read_only(path, flags, *args, **kwargs):
        if str(path).endswith(folder_lock.LOCK_NAME) and flags & os.O_CREAT:
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))
        return real_open(path, flags, *args, **kwargs)

    monkeypatch.setattr(folder_lock.os, "open", read_only)
    out = tmp_path / "out"
    assert main(_cli_args(dataset, out)) == 2
    assert _one_line(capsys) == f"error: {out}/.lock: Read-only file system (EROFS)"


def test_an_os_error_in_a_worker_is_one_line(dataset, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "train").write_text("a file where the train/ folder must go")  # EEXIST, raised in a worker
    assert main(_cli_args(dataset, out, "--workers", "2", "--pairs-per-scene", str(PAIRS))) == 2
    assert _one_line(capsys) == f"error: {out}/train: File exists (EEXIST)"


def test_one_undecodable_image_in_a_scene_info_file_skips_its_view_not_the_scene(synthetic_root, tmp_path):
    scene = open_source("megadepth", synthetic_root).load_scene(SCENE)
    root = _glue_factory_layout(synthetic_root, scene, tmp_path / "gf")
    bad = root / "Undistorted_SfM" / SCENE / "images" / scene.views[1].name
    bad.write_bytes(b"not an image at all")
    loaded = open_source("megadepth", root, trust_pickle=True).load_scene(SCENE)
    assert [v.name for v in loaded.views] == [v.name for v in scene.views if v.name != bad.name]
    assert loaded.skipped.counts["bad-image"] == 1
    assert np.array_equal(loaded.views[0].camera.K, scene.views[0].camera.K)
