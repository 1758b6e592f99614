"""Full disks and read-only folders for ``oetr pairs``, ``match`` and ``reconstruct``: one line naming the file
(exit 2), nothing left under a final name, an earlier file kept whole. Injected as the kernel reports them
(:mod:`failing_disks`); one real full disk, a small tmpfs, where this machine lets us mount one."""

from __future__ import annotations

import errno
import importlib
import json
import os
import resource
import shutil
import subprocess
import sys
from collections import namedtuple

import cv2
import numpy as np
import pytest
from failing_disks import full_disk, read_only

from oetr.cli.main import main
from oetr.utils.files import file_digest
from oetr.utils.folder_lock import FolderLock

# oetr.sfm exports the function reconstruct, which hides its module of that name from attribute access
reconstruct_module = importlib.import_module("oetr.sfm.reconstruct")


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    """Three overlapping 200x200 crops of one blurred-noise picture (SIFT finds and matches keypoints)."""
    folder = tmp_path_factory.mktemp("images")
    noise = (np.random.default_rng(0).random((200, 260)) * 255).astype(np.uint8)
    picture = cv2.GaussianBlur(noise, (0, 0), 1.5)
    for i in range(3):
        cv2.imwrite(str(folder / f"{i}.png"), np.ascontiguousarray(picture[:, 30 * i : 30 * i + 200]))
    return folder


@pytest.fixture(scope="module")
def matched(images, tmp_path_factory):
    """``(pairs file, match folder)`` of the three images, exhaustive."""
    folder = tmp_path_factory.mktemp("matched")
    assert main(["pairs", "--images", str(images), "--out", str(folder / "pairs.txt"), "--exhaustive"]) == 0
    args = ["match", "-q", "--images", str(images), "--pairs", str(folder / "pairs.txt"), "--overlap", "none"]
    assert main([*args, "--out", str(folder / "match")]) == 0
    return folder / "pairs.txt", folder / "match"


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def UNCHANGED(out) -> str:
    return f"nothing in {out} was changed"


def _outputs(folder) -> list[str]:
    """What ``folder`` holds but its lock file (which stays, as a lock file does)."""
    return sorted(p.name for p in folder.iterdir() if p.name != ".lock")


def _leftovers(folder) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if ".partial" in p.name)


def test_pairs_on_a_full_disk_keeps_the_earlier_file(images, tmp_path, capsys, monkeypatch):
    out = tmp_path / "pairs.txt"
    out.write_text("0.png 1.png\n")
    full_disk(monkeypatch, limit=4)
    assert main(["pairs", "--images", str(images), "--out", str(out), "--exhaustive"]) == 2
    assert _error_line(capsys) == f"error: {out}: cannot write the pairs file (No space left on device)"
    assert out.read_text() == "0.png 1.png\n" and _leftovers(tmp_path) == []


def test_pairs_into_a_read_only_folder(images, tmp_path, capsys, monkeypatch):
    read_only(monkeypatch, tmp_path)
    out = tmp_path / "pairs.txt"
    assert main(["pairs", "--images", str(images), "--out", str(out), "--exhaustive"]) == 2
    assert _error_line(capsys) == f"error: {out}: cannot write the pairs file (Read-only file system)"


@pytest.mark.parametrize("limit", [0, 3000])  # nothing written; the disk full in the middle of features.h5
def test_match_on_a_full_disk_is_one_line_and_leaves_no_file(images, matched, tmp_path, capsys, monkeypatch, limit):
    pairs, _ = matched
    out = tmp_path / "match"
    full_disk(monkeypatch, limit)
    assert main(["match", "-q", "--images", str(images), "--pairs", str(pairs), "--out", str(out)]) == 2
    assert _error_line(capsys) == f"error: {out}/features.h5: No space left on device (ENOSPC); {UNCHANGED(out)}"
    assert _outputs(out) == []


def test_match_into_a_read_only_folder(images, matched, tmp_path, capsys, monkeypatch):
    pairs, _ = matched
    read_only(monkeypatch, tmp_path)
    out = tmp_path / "match"
    assert main(["match", "-q", "--images", str(images), "--pairs", str(pairs), "--out", str(out)]) == 2
    assert _error_line(capsys) == f"error: {out}: cannot create the output folder (Read-only file system)"


def test_reconstruct_into_a_read_only_folder(images, matched, tmp_path, capsys, monkeypatch):
    _, match = matched
    read_only(monkeypatch, tmp_path)
    out = tmp_path / "sfm"
    assert main(["reconstruct", "--images", str(images), "--matches", str(match), "--out", str(out)]) == 2
    assert _error_line(capsys) == f"error: {out}: Read-only file system (EROFS)"


def test_reconstruct_on_a_full_disk_names_the_database_and_removes_it(images, matched, tmp_path, capsys, monkeypatch):
    """pycolmap reports a full disk as ``RuntimeError: No registered database factory succeeded.``"""
    _, match = matched

    def write_database_on_a_full_disk(path, *args, **kwargs):
        path.write_bytes(b"SQLite format 3\0")  # what SQLite had written when the disk filled up
        raise RuntimeError("No registered database factory succeeded.")

    monkeypatch.setattr(reconstruct_module, "write_database", write_database_on_a_full_disk)
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(reconstruct_module.shutil, "disk_usage", lambda path: usage(1 << 30, 1 << 30, 0))
    out = tmp_path / "sfm"
    assert main(["reconstruct", "--images", str(images), "--matches", str(match), "--out", str(out)]) == 2
    assert _error_line(capsys) == f"error: {out}/database.db: No space left on device (ENOSPC); {UNCHANGED(out)}"
    assert _outputs(out) == []


def test_reconstruct_refuses_images_above_the_pixel_limit(images, matched, tmp_path, capsys):
    _, match = matched
    args = ["reconstruct", "--images", str(images), "--matches", str(match), "--out", str(tmp_path / "sfm")]
    assert main([*args, "--max-pixels", "30000"]) == 2
    line = _error_line(capsys)
    assert (
        line
        == f"error: {images}/0.png: 200x200 image: 40,000 pixels, above the limit of 30,000 (--max-pixels raises it)"
    )
    assert not (tmp_path / "sfm").exists()


@pytest.fixture
def tmpfs(tmp_path):
    """A 256 KB tmpfs at ``tmp_path/full`` (skips where mounting is not allowed)."""
    mount = tmp_path / "full"
    mount.mkdir()
    if shutil.which("mount") is None or os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mount)], capture_output=True)
    if done.returncode:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip()}")
    yield mount
    subprocess.run(["umount", str(mount)], check=True)


def test_match_on_a_real_full_disk(images, matched, tmpfs):
    """HDF5's own file driver segfaulted here (exit 139) after eight tracebacks; in a subprocess for that reason."""
    pairs, _ = matched
    (tmpfs / "filler").write_bytes(bytes(200_000))
    out = tmpfs / "match"
    command = [sys.executable, "-m", "oetr.cli.main", "match", "-q", "--images", str(images), "--pairs", str(pairs)]
    done = subprocess.run([*command, "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip() == f"error: {out}/features.h5: No space left on device (ENOSPC); {UNCHANGED(out)}"
    assert _outputs(out) == []


def test_match_under_a_file_size_limit(images, matched, tmp_path):
    """``ulimit -f``: writes fail with EFBIG (Python ignores SIGXFSZ); one line naming the file. In a subprocess:
    HDF5 that saw a write fail crashed the process at exit."""
    pairs, _ = matched
    out = tmp_path / "match"
    command = [sys.executable, "-m", "oetr.cli.main", "match", "-q", "--images", str(images), "--pairs", str(pairs)]
    limit = lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (64 * 1024, resource.RLIM_INFINITY))  # noqa: E731
    done = subprocess.run([*command, "--out", str(out)], capture_output=True, text=True, timeout=300, preexec_fn=limit)
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip() == f"error: {out}/features.h5: File too large (EFBIG); {UNCHANGED(out)}"
    assert _outputs(out) == []


def _bytes(folder) -> dict:
    return {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file() and p.name != ".lock"}


def test_match_failing_after_features_keeps_every_earlier_output(images, matched, tmp_path, capsys, monkeypatch):
    """The three files are one commit: a disk that fills at matches.h5 leaves the earlier features.h5 too."""
    pairs, earlier = matched
    out = tmp_path / "match"
    shutil.copytree(earlier, out)
    before = _bytes(out)

    def full(path, *args):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr("oetr.hloc.match.write_matches", full)
    args = ["match", "-q", "--images", str(images), "--pairs", str(pairs), "--out", str(out), "--overlap", "none"]
    assert main([*args, "--max-keypoints", "64"]) == 2
    assert _error_line(capsys) == f"error: {out}/matches.h5: No space left on device (ENOSPC); {UNCHANGED(out)}"
    assert _bytes(out) == before and _outputs(out) == sorted(before)


def test_a_second_match_into_a_folder_being_written_is_refused(images, matched, tmp_path, capsys):
    pairs, _ = matched
    out = tmp_path / "match"
    out.mkdir()
    args = ["match", "-q", "--images", str(images), "--pairs", str(pairs), "--out", str(out), "--overlap", "none"]
    with FolderLock(out):
        assert main(args) == 2
        assert _error_line(capsys).startswith(f"error: {out} is being written by pid {os.getpid()} on ")
    assert _outputs(out) == []
    assert main(args) == 0


def test_the_summary_names_the_files_it_was_written_with(matched):
    _, match = matched
    summary = json.loads((match / "summary.json").read_text())
    assert summary["outputs"] == {name: file_digest(match / name) for name in ("features.h5", "matches.h5")}


def _tree(folder) -> dict:
    return {
        str(p.relative_to(folder)): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.name != ".lock"
    }


@pytest.mark.parametrize("failure", ["mapping", "interrupt"])
def test_a_failed_reconstruct_keeps_the_earlier_database_and_models(
    images, matched, tmp_path, capsys, monkeypatch, failure
):
    _, match = matched
    out = tmp_path / "sfm"
    args = ["reconstruct", "--images", str(images), "--matches", str(match), "--out", str(out)]
    main(args)
    capsys.readouterr()
    before = _tree(out)
    assert {"database.db", "reconstruction.json"} <= set(before)

    def refused(*args, **kwargs):
        if failure == "interrupt":
            raise KeyboardInterrupt
        raise ValueError("Check failed: options_->Check()")  # what pycolmap says of an option it refuses

    monkeypatch.setattr(reconstruct_module, "_map", refused)
    assert main(args) == (130 if failure == "interrupt" else 2)
    assert _tree(out) == before


def test_reconstruct_refuses_match_files_of_two_runs(images, matched, tmp_path, capsys):
    """features.h5 of one run beside the matches.h5 and summary.json of another: refused before anything is read."""
    pairs, match = matched
    mixed = tmp_path / "mixed"
    shutil.copytree(match, mixed)
    other = tmp_path / "other"
    command = ["match", "-q", "--images", str(images), "--pairs", str(pairs), "--overlap", "none"]
    assert main([*command, "--out", str(other), "--max-keypoints", "64"]) == 0
    shutil.copy(other / "features.h5", mixed / "features.h5")
    args = ["reconstruct", "--images", str(images), "--matches", str(mixed), "--out", str(tmp_path / "sfm")]
    assert main(args) == 2
    assert _error_line(capsys) == (
        f"error: {mixed}/features.h5: not the file {mixed}/summary.json was written with (another run's?); "
        f"run oetr match --out {mixed} again"
    )
