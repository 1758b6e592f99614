"""Load test of build safety: a build with workers, killed (SIGKILL) at random moments and resumed, and
two builds started at once into one folder, end with ``pairs.jsonl`` and shards byte-identical to an
uninterrupted build; no process of a killed build survives it, nothing is written after a kill.

``OETR_LOAD_KILLS`` sets the number of kills: 3 by default (what the test suite runs), 20 with
``make loadtest``; one concurrent pair of builds per four kills (at least one).
"""

from __future__ import annotations

import os
import random
import shutil
import subprocess
import time

import pytest
from build_processes import output_differences, snapshot, start_build, wait_until_gone

from datagen.synth.generate import SynthSettings, write_synthetic

KILLS = int(os.environ.get("OETR_LOAD_KILLS", "3"))
CONCURRENT = max(1, KILLS // 4)
# Every pair of every scene, three samples a shard: many shards, so kills land inside scenes too.
FLAGS = ("--workers", "2", "--pairs-per-scene", "0", "--shard-size", "3")

pytestmark = pytest.mark.load


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("load_src")
    write_synthetic(root, SynthSettings(scenes=6, views=6, seed=5, long_side=160, points_per_view=200), progress=False)
    return root


@pytest.fixture(scope="module")
def reference(dataset, tmp_path_factory):
    """An uninterrupted build, and how long it took (the range of the random kill moments)."""
    out = tmp_path_factory.mktemp("load_ref")
    start = time.monotonic()
    build, _ = start_build(dataset, out, *FLAGS)
    _, err = build.communicate()
    assert build.returncode == 0, err
    return out, time.monotonic() - start


def test_builds_killed_at_random_moments_and_resumed_end_byte_identical(dataset, reference, tmp_path):
    expected, duration = reference
    rng = random.Random(int(os.environ.get("OETR_LOAD_SEED", "0")))
    out = tmp_path / "out"
    kills = finished = 0
    while kills < KILLS:
        build, mark = start_build(dataset, out, *FLAGS, stderr=subprocess.DEVNULL)
        try:
            build.wait(timeout=rng.uniform(0, duration))
        except subprocess.TimeoutExpired:
            build.kill()
            build.wait()
            kills += 1
            at_kill = snapshot(out) if out.is_dir() else {}
            assert wait_until_gone(mark) == [], f"kill {kills}: processes of the build are still running"
            assert (snapshot(out) if out.is_dir() else {}) == at_kill, f"kill {kills}: files written after it"
        else:  # the resumed build finished before its kill: check it, and start again from nothing
            assert build.returncode == 0
            assert output_differences(out, expected) == []
            shutil.rmtree(out)
            finished += 1
    build, _ = start_build(dataset, out, *FLAGS)
    _, err = build.communicate()
    assert build.returncode == 0, err
    assert output_differences(out, expected) == []
    print(f"{kills} kills survived ({finished} builds finished between them), output byte-identical")


def test_two_builds_at_once_into_one_folder(dataset, reference, tmp_path):
    expected, duration = reference
    rng = random.Random(int(os.environ.get("OETR_LOAD_SEED", "0")))
    for attempt in range(CONCURRENT):
        out = tmp_path / f"out{attempt}"
        first, _ = start_build(dataset, out, *FLAGS)
        time.sleep(rng.uniform(0, duration / 2) if attempt else 0.0)  # the first pair starts together
        second, _ = start_build(dataset, out, *FLAGS)
        outcomes = [(build, *build.communicate()) for build in (first, second)]
        for build, _, err in outcomes:
            other = second if build is first else first
            if build.returncode != 0:  # refused by the lock, in one line naming the other build
                assert build.returncode == 2
                assert len(err.strip().splitlines()) == 1, err
                assert err.startswith(f"error: {out} is being built by pid {other.pid} on "), err
        assert any(build.returncode == 0 for build, *_ in outcomes)
        assert output_differences(out, expected) == []
