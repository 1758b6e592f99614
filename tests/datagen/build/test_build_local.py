"""``datagen build`` in local workers, a scene's scoring in chunks: the bytes of a build in one process, the
chunks really spread over the workers, the jobs that follow from each result, the progress per scene."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from build_processes import PAIRS, assert_same_build, small_config, small_scenes

import datagen.build.local
import datagen.build.run
from datagen.build.local import SceneJob, Schedule, local_task
from datagen.build.run import run_build
from datagen.build.scene import HELD, SceneFailure
from datagen.cli.main import main
from datagen.errors import SkipCounter
from datagen.training_pairs.selection import PairPlan, ScoredChunk

SCENE = "synth001"  # 13 to 15 candidates: four chunks of at most 4


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return small_scenes(tmp_path_factory.mktemp("local_src"), seed=5)


@pytest.fixture(scope="module")
def one_scene(dataset):
    """The configuration of a build of one scene."""
    return dataclasses.replace(small_config(dataset), scenes=[SCENE])


@pytest.fixture(scope="module")
def reference(one_scene, tmp_path_factory):
    """The scene built by one worker, in this process (unchunked)."""
    out = tmp_path_factory.mktemp("local_ref")
    run_build(one_scene, out, progress=False)
    return out


@pytest.fixture
def recorded(monkeypatch):
    """What the build's schedule started where (``(worker, job)``), and each scene's progress reports."""
    started, reports = [], {}

    class Recorded(Schedule):
        def pick(self, waiting, idle):
            choice = super().pick(waiting, idle)
            if choice is not None:
                started.append((choice[1], choice[2][2]))
            return choice

    class Board(datagen.build.run.ProgressBoard):
        def update(self, scene, stage, done, total):
            reports.setdefault(scene, []).append((stage, done, total))

    monkeypatch.setattr(datagen.build.local, "Schedule", Recorded)
    monkeypatch.setattr(datagen.build.run, "ProgressBoard", Board)
    return started, reports


def test_one_scene_in_two_workers_is_the_build_of_one(one_scene, reference, recorded, tmp_path):
    started, reports = recorded
    run_build(one_scene, tmp_path / "out", workers=2, progress=False, score_chunk=4)
    assert_same_build(tmp_path / "out", reference)
    chunks = [(worker, job.start, job.stop) for worker, job in started if job.kind == "chunk"]
    assert len(chunks) == 4 and [a for _, a, _ in chunks] == sorted(a for _, a, _ in chunks)
    assert {worker for worker, _, _ in chunks} == {0, 1}, "the scoring was not spread over both workers"
    assert [job.kind for _, job in started] == ["plan", "chunk", "chunk", "chunk", "chunk", "write"]
    # The scene's bar: loaded, its pairs scored (all chunks added up, never backwards), written.
    score = [(done, total) for stage, done, total in reports[SCENE] if stage == "score"]
    n = chunks[-1][2]
    assert score[-1] == (n, n) and [d for d, _ in score] == sorted(d for d, _ in score)
    assert {t for _, t in score} == {n} and reports[SCENE][-1][0] == "done"


def test_unchunked_scenes_in_two_workers_are_the_build_of_one(dataset, recorded, tmp_path):
    started, _ = recorded
    run_build(small_config(dataset), tmp_path / "one", progress=False)
    run_build(small_config(dataset), tmp_path / "two", workers=2, progress=False)
    assert_same_build(tmp_path / "two", tmp_path / "one")
    # Each scene's write job (which scores it) runs where its plan did: a scene is read once.
    where = {(job.scene, job.kind): worker for worker, job in started}
    assert len(where) == 8 and all(where[s, "write"] == where[s, "plan"] for s, _ in where)


def test_score_chunk_applies_to_local_workers(dataset, tmp_path, capsys):
    args = ["-q", "build", "--source", "synthetic", "--root", str(dataset), "--pairs-per-scene", str(PAIRS)]
    assert main([*args, "--out", str(tmp_path / "out"), "--workers", "2", "--score-chunk", "5"]) == 0
    assert main([*args, "--out", str(tmp_path / "bad"), "--score-chunk", "0"]) == 2
    assert capsys.readouterr().err.strip() == "error: --score-chunk must be at least 1"


# --------------------------------------------------------------------------------------------------
# The schedule alone, with results made up


def _plan(n: int) -> PairPlan:
    pairs = np.stack([np.zeros(n, int), np.arange(1, n + 1)], axis=1)
    return PairPlan(pairs, np.zeros(n, int), n, "sparse-points", True, SkipCounter())


def _scored(job: SceneJob) -> tuple[ScoredChunk, dict]:
    return ScoredChunk(job.start, job.stop, [], SkipCounter(), {}), {"score": 1.0}


def _waiting(*jobs: SceneJob) -> list[tuple]:
    return [(None, None, job) for job in jobs]


def _where(choice) -> tuple[int, int] | None:
    """``(job index, worker)`` of a pick."""
    return None if choice is None else choice[:2]


LOADED = object()  # stands for a loaded scene, as a plan job returns it


def test_a_worker_holds_its_scene_from_the_plan_to_the_write_and_nothing_after(one_scene, tmp_path):
    report = lambda *_: None  # noqa: E731
    plan, seconds, loaded = local_task(one_scene, tmp_path, SceneJob("plan", SCENE, "train"), report)
    assert HELD.key == (one_scene, SCENE, "") and HELD.scene is loaded and "load_scene" in seconds
    write = SceneJob("write", SCENE, "train", plan, seconds=seconds)
    stats = local_task(one_scene, tmp_path, write, report)
    assert stats["pairs"] > 0 and "load_scene" in stats["seconds"]
    assert HELD.key is None and HELD.scene is None and HELD.scorer is None  # an idle worker holds no depth maps


def test_a_planned_scene_is_cut_and_its_chunks_lead_to_its_write():
    schedule = Schedule([("a", "train")], workers=2, chunk=4, report=lambda *_: None)
    (plan,) = schedule.first_jobs()
    chunks, finished = schedule.follow(plan, (_plan(10), {"load_scene": 1.0}, LOADED))
    assert finished is None
    assert [(j.kind, j.start, j.stop) for j in chunks] == [("chunk", 0, 3), ("chunk", 3, 6), ("chunk", 6, 10)]
    assert schedule.follow(chunks[1], _scored(chunks[1])) == ([], None)
    assert schedule.follow(chunks[0], _scored(chunks[0])) == ([], None)
    (write,), finished = schedule.follow(chunks[2], _scored(chunks[2]))
    assert finished is None and write.kind == "write" and [c.start for c in write.chunks] == [0, 3, 6]
    assert write.seconds == {"load_scene": 1.0, "score": 3.0}
    assert schedule.follow(write, {"pairs": 3}) == ([], ("a", {"pairs": 3}))


def test_a_small_scene_is_written_by_one_job_that_scores_it():
    """A scene with no more candidates than a chunk is not cut: its plan is followed by one write job, which
    scores every candidate itself (it carries the plan and no scored chunks); one candidate more and the
    scene is cut into chunks covering all of them."""
    schedule = Schedule([("a", "train"), ("b", "val")], workers=2, chunk=4, report=lambda *_: None)
    plan_a, plan_b = schedule.first_jobs()
    small = _plan(4)
    jobs, finished = schedule.follow(plan_a, (small, {"load_scene": 1.0}, LOADED))
    assert finished is None and [job.kind for job in jobs] == ["write"]
    (write,) = jobs
    assert (write.scene, write.split, write.chunks, write.seconds) == ("a", "train", (), {"load_scene": 1.0})
    assert write.plan is small
    chunks, finished = schedule.follow(plan_b, (_plan(5), {}, LOADED))
    assert finished is None and {job.kind for job in chunks} == {"chunk"} and len(chunks) == 2
    assert [(job.start, job.stop) for job in chunks] == [(0, 2), (2, 5)]


def test_a_failed_plan_or_chunk_is_the_scene_failure_once_every_chunk_answered():
    failure = SceneFailure("empty-scene", "no views")
    schedule = Schedule([("a", "train"), ("b", "val")], workers=2, chunk=4, report=lambda *_: None)
    plan_a, plan_b = schedule.first_jobs()
    assert schedule.follow(plan_b, failure) == ([], ("b", failure))
    chunks, _ = schedule.follow(plan_a, (_plan(8), {}, LOADED))
    assert schedule.follow(chunks[0], failure) == ([], None)  # the other chunk is still running
    assert schedule.follow(chunks[1], _scored(chunks[1])) == ([], ("a", failure))


def _two_scenes_under_way() -> tuple[Schedule, SceneJob]:
    """Worker 1 scoring scene a's first chunk, worker 0 planning scene b; a's second chunk waiting."""
    schedule = Schedule([("a", "train"), ("b", "train")], workers=2, chunk=4, report=lambda *_: None)
    plan_a, plan_b = schedule.first_jobs()
    assert _where(schedule.pick(_waiting(plan_a, plan_b), [0, 1])) == (0, 1)
    (chunk_a0, chunk_a1), _ = schedule.follow(plan_a, (_plan(8), {}, LOADED))
    _, _, (_, _, sent) = schedule.pick(_waiting(plan_b, chunk_a0, chunk_a1), [0, 1])
    assert sent == chunk_a0 and sent.loaded is None  # its own scene's job, not the oldest; it holds the scene
    assert _where(schedule.pick(_waiting(plan_b, chunk_a1), [0])) == (0, 0)  # a new scene before another's
    return schedule, chunk_a1


def test_an_idle_worker_takes_a_chunk_of_a_scene_whose_holder_is_still_reading_it():
    schedule, chunk_a1 = _two_scenes_under_way()
    n, worker, (_, _, sent) = schedule.pick(_waiting(chunk_a1), [0])
    assert (n, worker) == (0, 0) and sent.loaded is LOADED  # sent with the scene: worker 0 does not load it


def test_an_idle_worker_waits_rather_than_take_a_chunk_of_a_scene_under_way():
    schedule, chunk_a1 = _two_scenes_under_way()
    schedule.progress("a", "score", 2, 8)  # worker 1 has scored pairs of scene a
    assert schedule.pick(_waiting(chunk_a1), [0]) is None
    assert _where(schedule.pick(_waiting(chunk_a1), [1, 0])) == (0, 1)  # worker 1 is done: it takes its scene's
    assert _where(schedule.pick(_waiting(chunk_a1), [0, 1])) == (0, 1)  # every worker idle: someone takes it


def test_chunks_progress_is_added_up_per_scene():
    reports = []
    schedule = Schedule([("a", "train")], workers=2, chunk=4, report=lambda *r: reports.append(r))
    (plan,) = schedule.first_jobs()
    schedule.progress("a", "load", 0, 1)
    chunks, _ = schedule.follow(plan, (_plan(8), {}, LOADED))
    schedule.progress("a", "score", 4, 8)  # the second chunk's first pair, scored from the plan's start
    schedule.progress("a", "score", 2, 8)  # the first chunk's third
    schedule.follow(chunks[1], _scored(chunks[1]))
    assert reports == [("a", "load", 0, 1), *[("a", "score", 0, 8)] * 2, ("a", "score", 2, 8), ("a", "score", 6, 8)]
