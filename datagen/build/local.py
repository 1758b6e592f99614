"""``datagen build`` in local worker processes, a scene's pair scoring in chunks as on Ray, so that a build of
a few huge scenes keeps every worker busy.

Each scene is the same three steps as a Ray scene (:mod:`datagen.build.ray`): a *plan* job (load the scene,
find its candidates: :func:`datagen.training_pairs.selection.plan_pairs`); for more than ``score_chunk`` candidates,
*chunk* jobs, one per slice of :meth:`~datagen.training_pairs.selection.PairPlan.chunks`; a *write* job that chooses
the pairs from the chunks (or, for a smaller scene, scores them itself) and writes the scene
(:func:`datagen.build.scene.write_chosen`). The output depends on neither the cut nor which worker ran what.

A worker keeps the last scene it loaded, with its depth maps (:class:`datagen.build.scene.HeldScene`): reading and
sampling a view's depth map costs as much as scoring tens of pairs (at 1600 px, about 170 ms against 8 ms a pair),
and a chunk's pairs use most of a scene's views. An idle worker takes, in this order, the next job of the scene it
holds; a new scene; a chunk of a scene none of whose pairs is scored yet (its holder is still reading the depth
maps, which the two then read side by side); else it waits. A build of many scenes thus runs each scene in one
worker, reading it once as a whole-scene job would, and a build of fewer huge scenes than workers spreads them over
all. A chunk of a scene well under way is not taken by another worker: reading its views would cost that worker
more than the holder needs to score it.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from itertools import chain
from pathlib import Path

from datagen.build.scene import HELD, Report, SceneFailure, scene_task, write_chosen
from datagen.config import BuildSettings
from datagen.errors import BadInputError
from datagen.scene import Scene
from datagen.timing import StageTimer
from datagen.training_pairs.selection import PairPlan, ScoredChunk, plan_pairs, score_chunk
from datagen.workers.pool import WorkerPool

TARGET = "datagen.build.local:local_task"


@dataclass(frozen=True)
class SceneJob:
    """One job of a scene: ``kind`` ``"plan"``, ``"chunk"`` (``plan.pairs[start:stop]``) or ``"write"`` (from
    ``chunks``, with ``seconds`` per stage of the scene's earlier jobs). A scene pickles in milliseconds
    where loading it takes seconds (its SfM model read point by point), hence ``loaded``."""

    kind: str
    scene: str
    split: str
    plan: PairPlan | None = None
    start: int = 0
    stop: int = 0
    chunks: tuple[ScoredChunk, ...] = ()
    seconds: dict[str, float] = field(default_factory=dict)
    loaded: Scene | None = None  # for a worker that does not hold the scene: the scene as its plan job loaded it

    def __repr__(self) -> str:  # in messages: not the plan's arrays
        pairs = f" (pairs {self.start}:{self.stop})" if self.kind == "chunk" else ""
        return f"{self.kind} job of scene {self.scene}{pairs}"


def local_task(config: BuildSettings, out: Path, job: SceneJob, report: Report):
    """A worker's job: a plan's ``(PairPlan, seconds, Scene)``, a chunk's ``(ScoredChunk, seconds)``, a
    write's statistics; or a ``SceneFailure``."""
    timer = StageTimer()
    if job.kind == "plan":
        report(job.scene, "load", 0, 1)
    try:
        scene, scorer = HELD.get(config, job.scene, timer, job.loaded)
        if job.kind == "plan":
            return plan_pairs(scene, config), dict(timer.seconds), scene
        if job.kind == "chunk":
            progress = lambda *step: report(job.scene, *step)  # noqa: E731
            return score_chunk(scene, job.plan, scorer, job.start, job.stop, progress), dict(timer.seconds)
        timer.add(job.seconds)
        try:
            return write_chosen(config, scene, job.split, out, job.plan, list(job.chunks), scorer, timer, report)
        finally:
            HELD.release()  # the scene's last job: an idle worker holds no depth maps
    except BadInputError as e:
        return SceneFailure(e.reason, str(e))


@dataclass
class _Scene:
    """The parent's record of a scene in flight."""

    split: str
    plan: PairPlan | None = None
    chunks: list[tuple[int, int]] = field(default_factory=list)
    scored: dict[int, ScoredChunk] = field(default_factory=dict)  # by start
    progress: dict[int, int] = field(default_factory=dict)  # pairs scored, by chunk start
    answered: int = 0  # chunk jobs finished
    scene: Scene | None = None  # while its chunks may go to other workers (none of its pairs is scored yet)
    timer: StageTimer = field(default_factory=StageTimer)
    failure: SceneFailure | None = None


class Schedule:
    """The parent's side of a pooled build: which job runs where, the jobs that follow from each result, and
    each scene's progress (its chunks' pairs scored, added up)."""

    def __init__(self, jobs: list[tuple[str, str]], workers: int, chunk: int, report: Report):
        self.scenes = {scene_id: _Scene(split) for scene_id, split in jobs}
        self.workers, self.chunk, self.report = workers, chunk, report
        self.held: dict[int, str] = {}  # worker -> the scene of its last job

    def first_jobs(self) -> list[SceneJob]:
        return [SceneJob("plan", scene_id, state.split) for scene_id, state in self.scenes.items()]

    def pick(self, waiting: list[tuple], idle: list[int]) -> tuple[int, int, tuple] | None:
        """Which waiting job (``(config, out, SceneJob)``) which idle worker takes, if any (see the module
        docstring), sent with the loaded scene to a worker that does not hold it; with every worker idle,
        at least the oldest job."""
        jobs = [job for _, _, job in waiting]
        held = ((n, w) for w in reversed(idle) for n, job in enumerate(jobs) if job.scene == self.held.get(w))
        new = ((n, idle[-1]) for n, job in enumerate(jobs) if job.kind == "plan")
        cold = ((n, idle[-1]) for n, job in enumerate(jobs) if self.scenes[job.scene].scene is not None)
        everyone_idle = [(0, idle[-1])] if len(idle) == self.workers else []
        choice = next(chain(held, new, cold, everyone_idle), None)
        if choice is None:
            return None
        (n, worker), (config, out, job) = choice, waiting[choice[0]]
        loaded = self.scenes[job.scene].scene
        if loaded is not None and self.held.get(worker) != job.scene:
            job = replace(job, loaded=loaded)
        self.held[worker] = job.scene
        return n, worker, (config, out, job)

    def progress(self, scene_id: str, stage: str, done: int, total: int) -> None:
        state = self.scenes[scene_id]
        if stage == "score" and state.chunks:  # ``done`` counts from the plan's start: find its chunk
            start = max(a for a, _ in state.chunks if a <= done)
            state.progress[start] = done - start
            done = sum(state.progress.values())
            if done:  # under way: its chunks stay with the workers that hold it
                state.scene = None
        self.report(scene_id, stage, done, total)

    def follow(self, job: SceneJob, result) -> tuple[list[SceneJob], tuple[str, dict | SceneFailure] | None]:
        """The jobs that follow from ``result``, and the scene's ``(scene, statistics or SceneFailure)`` once
        it is finished."""
        state = self.scenes[job.scene]
        if job.kind == "write" or (job.kind == "plan" and isinstance(result, SceneFailure)):
            del self.scenes[job.scene]
            return [], (job.scene, result)
        if job.kind == "plan":
            state.plan, seconds, scene = result
            state.timer.add(seconds)
            state.chunks = state.plan.chunks(self.chunk)
            if not state.chunks:
                return [self._write(job.scene)], None
            state.scene = scene
            self.report(job.scene, "score", 0, len(state.plan))
            return [SceneJob("chunk", job.scene, state.split, state.plan, a, b) for a, b in state.chunks], None
        state.answered += 1
        state.scene = None
        if isinstance(result, SceneFailure):
            state.failure = state.failure or result
        else:
            scored, seconds = result
            state.scored[job.start] = scored
            state.timer.add(seconds)
            state.progress[job.start] = job.stop - job.start
            self.report(job.scene, "score", sum(state.progress.values()), len(state.plan))
        if state.answered < len(state.chunks):
            return [], None
        if state.failure:  # the scene changed since it was planned; its other chunks' results go unused
            del self.scenes[job.scene]
            return [], (job.scene, state.failure)
        return [self._write(job.scene)], None

    def _write(self, scene_id: str) -> SceneJob:
        state = self.scenes[scene_id]
        chunks = tuple(state.scored[a] for a, _ in state.chunks)
        return SceneJob("write", scene_id, state.split, state.plan, chunks=chunks, seconds=dict(state.timer.seconds))


def run_local(
    config: BuildSettings,
    jobs: list[tuple[str, str]],
    out: Path,
    workers: int,
    chunk: int,
    report: Report,
    keep_fds: tuple[int, ...] = (),
) -> Iterator[tuple[str, dict | SceneFailure]]:
    """Yield ``(scene, statistics or SceneFailure)`` for each ``(scene, split)`` of ``jobs`` as it is finished
    (in any order): in this process with one worker (a scene at a time, unchunked), else in a pool of
    ``workers`` processes that inherit ``keep_fds``. An exception raised by a job is raised here."""
    if workers <= 1:
        for scene_id, split in jobs:
            yield scene_task(config, scene_id, split, out, report)
        return
    if not jobs:
        return
    schedule = Schedule(jobs, workers, chunk, report)
    # Spawned interpreters, not forks: fork is unsafe with open3d/BLAS threads.
    with WorkerPool(workers, TARGET, keep_fds) as pool:
        first = [(config, out, job) for job in schedule.first_jobs()]
        for (_, _, job), result in pool.run(first, schedule.progress, schedule.pick):
            following, finished = schedule.follow(job, result)
            for next_job in following:
                pool.submit((config, out, next_job))
            if finished:
                yield finished
