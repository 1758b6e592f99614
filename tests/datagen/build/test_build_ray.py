"""``datagen build --executor ray`` on a real local Ray instance: the same bytes as a local build, a lost
worker retried, a killed driver resumed, SIGTERM to a driver handled as Ctrl-C, a scene with bad data
counted while the others are built, a second driver joining the running instance with ``--ray-address``."""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path

import pytest
from build_processes import (
    PAIRS,
    assert_same_build,
    processes_with,
    small_config,
    small_scenes,
    start_build,
    wait_until_gone,
)

from datagen.build.ray import KILL_TICKETS, MAX_RETRIES
from datagen.build.run import run_build
from datagen.cli.main import main

ray = pytest.importorskip("ray")

# What Ray prints when its core worker aborts on a failed internal check (e.g. task_manager.cc CompletePendingTask)
RAY_CHECK_FAILURE = "You have likely discovered a bug in Ray"
# The prefix of a line Ray forwards from its own processes to the driver's stderr ("(raylet) ...", "(pid=12) ...",
# "(score_chunk pid=12, ip=...) ..."), often in colour: the raylet's disk warning, for one, on a nearly full disk
RAY_FORWARDED = re.compile(r"^(\x1b\[[0-9;]*m)*\((raylet|[\w.]*\s?pid=\d+)")


def build_lines(err: str) -> list[str]:
    """The lines of a driver's stderr that are the build's own, without those Ray forwards from its processes."""
    return [line for line in err.strip().splitlines() if not RAY_FORWARDED.match(line)]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return small_scenes(tmp_path_factory.mktemp("ray_src"), seed=5)


@pytest.fixture(scope="module")
def reference(dataset, tmp_path_factory):
    """A local build, in this process."""
    out = tmp_path_factory.mktemp("ray_ref")
    run_build(small_config(dataset), out, progress=False)
    return out


@pytest.fixture(scope="module")
def cluster():
    """One local Ray instance for the module (start-up costs seconds); yields its scratch folder, with
    ``tickets/`` (the kill tickets its workers look for) and room for other instances' session folders.

    Ray's session folder holds Unix sockets, whose paths may not be long: a short folder under /tmp.
    The ticket variable is set before Ray starts, so that every worker inherits it.
    """
    temp = Path(tempfile.mkdtemp(prefix="oetr-ray-", dir="/tmp"))
    (temp / "tickets").mkdir()
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv(KILL_TICKETS, str(temp / "tickets"))
        ray.init(num_cpus=2, include_dashboard=False, _temp_dir=str(temp / "ray"), logging_level=logging.ERROR)
        try:
            yield temp
        finally:
            ray.shutdown()
    shutil.rmtree(temp, ignore_errors=True)


def test_ray_build_is_byte_identical_to_local(dataset, reference, cluster, tmp_path):
    run_build(small_config(dataset), tmp_path / "out", progress=False, executor="ray")
    assert_same_build(tmp_path / "out", reference)
    for stats in (tmp_path / "out" / "scenes").glob("*.json"):  # the plan task's loading is counted too
        assert "load_scene" in json.loads(stats.read_text())["stats"]["seconds"], stats.name


def test_a_lost_worker_is_retried_and_the_output_is_the_same(dataset, reference, cluster, tmp_path):
    ticket = cluster / "tickets" / "synth001"
    ticket.touch()  # the first attempt of synth001's task kills its worker
    run_build(small_config(dataset), tmp_path / "out", progress=False, executor="ray")
    assert not ticket.exists(), "no worker was killed"
    assert_same_build(tmp_path / "out", reference)


def test_scenes_scored_in_chunks_give_the_same_bytes(dataset, reference, cluster, tmp_path, monkeypatch):
    import datagen.build.run

    scored = {}

    class Board(datagen.build.run.ProgressBoard):
        def update(self, scene, stage, done, total):
            scored[scene] = (done, total)

    monkeypatch.setattr(datagen.build.run, "ProgressBoard", Board)
    monkeypatch.setattr("datagen.build.ray._cluster_cpus", lambda: 64)  # more CPUs than scenes: every one is cut
    run_build(small_config(dataset), tmp_path / "out", progress=False, executor="ray", score_chunk=4)
    assert scored == {f"synth00{k}": (4, 4) for k in range(4)}  # 13 to 15 candidates each: 4 chunks done
    assert_same_build(tmp_path / "out", reference)


def test_workers_lost_beyond_the_retries_end_the_build_in_one_line(dataset, cluster, tmp_path, capsys):
    for attempt in range(MAX_RETRIES + 1):  # every attempt of synth002's write task loses its worker
        (cluster / "tickets" / f"synth002.{attempt}").touch()
    out = tmp_path / "out"
    flags = ["--pairs-per-scene", str(PAIRS), "--executor", "ray"]
    assert main(["-q", "build", "--source", "synthetic", "--root", str(dataset), "--out", str(out), *flags]) == 2
    (err,) = build_lines(capsys.readouterr().err)
    assert err.startswith("error: scene synth002: write task failed on the cluster: ")
    assert err.endswith("finished scenes are kept, run the same command again to resume")
    assert not list((cluster / "tickets").iterdir())
    assert not (out / "manifest.json").exists()


def test_a_scene_with_bad_data_is_counted_the_others_built(dataset, reference, cluster, tmp_path, capsys):
    root = shutil.copytree(dataset, tmp_path / "src")
    for image in (root / "Undistorted_SfM" / "synth001" / "images").iterdir():
        image.unlink()
    out = tmp_path / "out"
    flags = ["--pairs-per-scene", str(PAIRS), "--executor", "ray"]
    assert main(["-q", "build", "--source", "synthetic", "--root", str(root), "--out", str(out), *flags]) == 0
    assert "skipped scenes: synth001" in capsys.readouterr().out
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["skipped_scenes"] == {"synth001": "empty-scene"}
    assert list(manifest["scenes"]) == ["synth000", "synth002", "synth003"]
    for scene in manifest["scenes"]:
        for shard in manifest["scenes"][scene]["shards"]:
            assert (out / shard).read_bytes() == (reference / shard).read_bytes()


def test_a_killed_driver_resumes_to_the_same_output(dataset, reference, cluster, tmp_path, monkeypatch):
    out = tmp_path / "out"
    monkeypatch.delenv("RAY_ADDRESS", raising=False)  # the driver starts its own local instance,
    monkeypatch.setenv("RAY_TMPDIR", str(cluster / "driver"))  # whose session folder goes with the module's
    flags = ("--pairs-per-scene", str(PAIRS), "--executor", "ray", "--workers", "1")
    driver, mark = start_build(dataset, out, *flags, stderr=subprocess.DEVNULL)
    while not list(out.glob("scenes/*.json")) and driver.poll() is None:
        time.sleep(0.02)
    driver.kill()
    driver.wait()
    assert driver.returncode == -signal.SIGKILL
    assert not (out / "manifest.json").exists(), "the build finished before it could be killed"
    # Ray's agents outlive a killed driver (its workers do not): stop what is left of its instance.
    for pid in wait_until_gone(mark, seconds=5):
        os.kill(pid, signal.SIGKILL)
    assert wait_until_gone(mark) == [] and not processes_with(mark)
    run_build(small_config(dataset), out, progress=False, executor="ray")
    assert_same_build(out, reference)


def test_sigterm_to_the_driver_is_one_line_and_the_build_resumes(dataset, reference, cluster, tmp_path):
    """Ray's handler (``sys.exit``) and native ones do not replace the build's: SIGTERM ends the driver as
    Ctrl-C does, its tasks cancelled, its finished scenes kept."""
    out = tmp_path / "out"
    address = ray.get_runtime_context().gcs_address
    flags = ("--pairs-per-scene", str(PAIRS), "--executor", "ray", "--ray-address", address)
    driver, _ = start_build(dataset, out, *flags)
    while not list(out.glob("scenes/*.json")) and driver.poll() is None:
        time.sleep(0.02)
    driver.terminate()
    _, err = driver.communicate(timeout=120)
    if driver.returncode == 0:
        pytest.skip("the build finished before SIGTERM reached it")
    if RAY_CHECK_FAILURE in err:  # a reply racing the cancellation aborts Ray's core worker (C++ CHECK)
        pytest.xfail("Ray's own CHECK failed while its tasks were cancelled (a Ray bug, not the build's)")
    assert driver.returncode == 143, err
    assert build_lines(err) == ["error: interrupted; finished scenes are kept, run the same command again to resume"]
    run_build(small_config(dataset), out, progress=False, executor="ray")
    assert_same_build(out, reference)


def test_executor_flags_are_checked(dataset, tmp_path, capsys, monkeypatch):
    args = ["build", "--source", "synthetic", "--root", str(dataset), "--out", str(tmp_path / "out")]
    assert main([*args, "--ray-address", "127.0.0.1:6379"]) == 2
    assert capsys.readouterr().err.strip() == "error: --ray-address needs --executor ray"
    assert main([*args, "--executor", "ray", "--score-chunk", "0"]) == 2
    assert capsys.readouterr().err.strip() == "error: --score-chunk must be at least 1"
    monkeypatch.setattr("datagen.build.ray.ray_available", lambda: False)
    assert main([*args, "--executor", "ray"]) == 2
    assert capsys.readouterr().err.strip() == 'error: --executor ray needs Ray: pip install "oetr[ray]"'
    assert not (tmp_path / "out").exists()


def test_a_driver_joins_a_running_cluster_with_ray_address(dataset, reference, cluster, tmp_path):
    address = ray.get_runtime_context().gcs_address
    flags = ("--pairs-per-scene", str(PAIRS), "--executor", "ray", "--ray-address", address)
    driver, _ = start_build(dataset, tmp_path / "out", *flags)
    _, err = driver.communicate(timeout=300)
    assert driver.returncode == 0, err
    assert_same_build(tmp_path / "out", reference)
