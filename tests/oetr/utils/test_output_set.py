"""A command's outputs as one commit (oetr.utils.output_set): all replaced or none, a killed commit finished by the
next run, one writer at a time."""

from __future__ import annotations

import errno
import json

import pytest

from oetr.utils.files import os_error_line
from oetr.utils.folder_lock import FolderBusyError, FolderLock
from oetr.utils.output_set import COMMIT, STAGING, OutputSet, UnchangedOutputError


def _earlier(out):
    out.mkdir()
    (out / "a.txt").write_text("old a")
    (out / "b.txt").write_text("old b")
    (out / "models").mkdir()
    (out / "models" / "0").write_text("old model")


def _contents(out) -> dict:
    return {str(p.relative_to(out)): p.read_text() for p in sorted(out.rglob("*")) if p.is_file() and p.name != ".lock"}


def test_a_commit_replaces_files_and_folders_together(tmp_path):
    out = tmp_path / "out"
    _earlier(out)
    with OutputSet(out) as outputs:
        outputs.staged("a.txt").write_text("new a")
        outputs.staged("models").mkdir()
        outputs.staged("models/1").write_text("new model")
        assert _contents(out)["a.txt"] == "old a"  # nothing moves before the commit
        outputs.commit(["a.txt", "models"], remove=["b.txt"])
    assert _contents(out) == {"a.txt": "new a", "models/1": "new model"}
    assert not (out / STAGING).exists()


@pytest.mark.parametrize("failure", ["error", "interrupt"])
def test_a_failed_run_changes_nothing(tmp_path, failure):
    out = tmp_path / "out"
    _earlier(out)
    before = _contents(out)
    with pytest.raises((UnchangedOutputError, KeyboardInterrupt)), OutputSet(out) as outputs:
        outputs.staged("a.txt").write_text("new a")

        def full(path):
            path.write_text("half")
            if failure == "interrupt":
                raise KeyboardInterrupt
            raise OSError(errno.ENOSPC, "No space left on device")

        outputs.write("b.txt", full)
    assert _contents(out) == before and not (out / STAGING).exists()


def test_a_write_error_names_the_final_output_and_says_nothing_changed(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(UnchangedOutputError) as caught, OutputSet(out) as outputs:
        outputs.write("x.h5", lambda path: (_ for _ in ()).throw(OSError(errno.ENOSPC, "No space left on device")))
    assert os_error_line(caught.value) == f"{out}/x.h5: No space left on device (ENOSPC); nothing in {out} was changed"


def test_a_commit_killed_half_way_is_finished_by_the_next_run(tmp_path):
    """The state a SIGKILL leaves after the list was written and one of three renames made."""
    out = tmp_path / "out"
    _earlier(out)
    staging = out / STAGING
    staging.mkdir()
    (staging / "b.txt").write_text("new b")
    (staging / "models").mkdir()
    (staging / "models" / "2").write_text("new model")
    (out / "a.txt").write_text("new a")  # already moved in
    (staging / COMMIT).write_text(json.dumps({"outputs": ["a.txt", "b.txt", "models"], "remove": []}))
    with OutputSet(out):
        assert _contents(out) == {"a.txt": "new a", "b.txt": "new b", "models/2": "new model"}
    assert not staging.exists()


@pytest.mark.parametrize("listed", [None, {"outputs": ["../escape"], "remove": []}, {"outputs": "a.txt"}])
def test_a_staging_folder_without_a_valid_list_is_dropped(tmp_path, listed):
    out = tmp_path / "out"
    _earlier(out)
    before = _contents(out)
    (out / STAGING).mkdir()
    (out / STAGING / "a.txt").write_text("half")
    if listed is not None:
        (out / STAGING / COMMIT).write_text(json.dumps(listed))
    with OutputSet(out):
        pass
    assert _contents(out) == before and not (tmp_path / "escape").exists()


def test_one_writer_at_a_time(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    with FolderLock(out), pytest.raises(FolderBusyError, match=f"{out} is being written by pid "):
        OutputSet(out).__enter__()
    assert not (out / STAGING).exists()
    with OutputSet(out) as outputs:  # the lock went with its holder
        outputs.staged("a").write_text("a")
        outputs.commit(["a"])


def test_committing_an_output_never_written_changes_nothing(tmp_path):
    out = tmp_path / "out"
    _earlier(out)
    before = _contents(out)
    with pytest.raises(FileNotFoundError, match="never written"), OutputSet(out) as outputs:
        outputs.staged("a.txt").write_text("new a")
        outputs.commit(["a.txt", "b.txt"])
    assert _contents(out) == before
