"""``datagen build --executor ray``: a build's scenes as Ray tasks, on a local instance or a cluster.

Each scene is a small graph of tasks, so that one huge scene does not hold up a cluster:

* a *plan* task loads the scene and finds the candidate pairs to score
  (:func:`datagen.training_pairs.selection.plan_pairs`);
* a scene with more than ``score_chunk`` candidates, and more than a CPU's share of those left to score
  (:class:`ChunkPolicy`), has them scored by several *chunk* tasks, each a slice of the plan
  (:func:`datagen.training_pairs.selection.score_chunk`), in parallel wherever the cluster has room;
* a *write* task chooses the pairs from the chunks (or, for a smaller scene, scores them itself) and
  writes the scene's shards and done file into the shared output folder, exactly as a local worker does.

The chosen pairs do not depend on how the plan is cut (:func:`datagen.training_pairs.selection.choose_pairs` takes the
chunks in order), so the output is byte-identical to a local build (whose workers run the same three steps,
:mod:`datagen.build.local`). Each task declares one CPU and the memory it is estimated to need from the
scene's image and depth sizes. A scene that fails for its data comes back as a ``SceneFailure`` result, not
an exception, so Ray does not retry it; a worker lost to the cluster (killed, out of memory, node gone) is
retried by Ray (``MAX_RETRIES``), and a retried write task builds the scene's shards from scratch
(``SceneShardWriter`` clears the work folder of the attempt that died). A worker keeps the last scene it
loaded and the depth maps it read (:data:`datagen.build.scene.HELD`), as a local worker does, and a worker
new to a scene takes it as the plan task loaded it: reading a view's depth map costs as much as scoring
tens of pairs. Ray is an optional extra: it is imported here, inside functions only.
"""

from __future__ import annotations

import importlib.util
import logging
import os
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from datagen.build.scene import HELD, SCORE_CHUNK, SceneFailure, write_chosen
from datagen.config import BuildSettings
from datagen.errors import BadInputError, ClusterError, logger
from datagen.scene import Scene
from datagen.timing import StageTimer
from datagen.training_pairs.selection import PairPlan, plan_pairs, score_chunk
from oetr.utils.signals import keeping_sigterm_handler

MISSING = '--executor ray needs Ray: pip install "oetr[ray]"'
MAX_RETRIES = 3
# Test hook: a folder of "kill tickets" (``<scene>``, ``<scene>.1``, ...). A scene's write task that finds
# one takes it and kills its own worker process, as a cluster losing the worker would
# (tests/datagen/build/test_build_ray.py).
KILL_TICKETS = "OETR_RAY_KILL_TICKETS"

# Memory a task declares: the worker's own (interpreter, numpy, open3d, cv2), plus the caches of the
# views it reads (depth maps up to the scorer's 1 GiB, JPEGs up to 512 MiB) and a pair in flight.
WORKER_BYTES = 1 << 30
DEPTH_CACHE_BYTES, IMAGE_CACHE_BYTES = 1 << 30, 1 << 29


def ray_available() -> bool:
    """Whether Ray can be imported (without importing it)."""
    return importlib.util.find_spec("ray") is not None


@dataclass(frozen=True)
class ScenePlan:
    """A planned scene: its candidates to score, and the scene as loaded, for workers that do not hold it (it
    pickles in milliseconds where loading it takes seconds: its SfM model read point by point). The tasks'
    memory is estimated from its views' sizes. ``seconds``: per stage, of the plan task (loading the scene).
    ``id``: this plan's own, the key a worker holds the scene under, so that a Ray session's workers, which
    outlive a build, never take the scene or depth maps of an earlier build for this one's."""

    plan: PairPlan
    scene: Scene
    seconds: dict[str, float] = field(default_factory=dict)
    id: str = ""

    @property
    def pixels(self) -> list[int]:
        """Width x height of each view."""
        return [v.camera.width * v.camera.height for v in self.scene.views]

    def write_memory(self) -> int:
        """Bytes the write task needs: every view's depth and JPEG (to the caches' bounds), a pair."""
        return _task_memory(self.pixels, images=True)

    def chunk_memory(self, start: int, stop: int) -> int:
        """Bytes a chunk task needs: the depth maps of the views its pairs use, a pair in flight."""
        views = set(self.plan.pairs[start:stop].ravel().tolist())
        return _task_memory([self.pixels[i] for i in sorted(views)], images=False)


def _task_memory(pixels: list[int], images: bool) -> int:
    depths = min(sum(4 * p for p in pixels), DEPTH_CACHE_BYTES)  # float32 maps
    jpegs = min(sum(p // 4 for p in pixels), IMAGE_CACHE_BYTES) if images else 0  # compressed RGB, generously
    pair = 2 * max(pixels, default=0) * (3 + 4 + 16)  # decoded RGB, depth, and the scorer's float64 grids
    return WORKER_BYTES + depths + jpegs + pair


def _kill_on_ticket(scene_id: str) -> None:
    tickets = os.environ.get(KILL_TICKETS)
    if not tickets:
        return
    for ticket in sorted(Path(tickets).glob(f"{scene_id}*")):
        if ticket.name != scene_id and not ticket.name.startswith(f"{scene_id}."):
            continue
        try:
            ticket.unlink()  # only one attempt can take a ticket
        except FileNotFoundError:
            continue
        os._exit(1)


def _ignore_progress(*_) -> None:
    """Progress within a task stays in the worker: the driver's bars count finished tasks."""


def plan_task(config: BuildSettings, scene_id: str) -> ScenePlan | SceneFailure:
    """The body of a scene's plan task."""
    timer, plan_id = StageTimer(), uuid.uuid4().hex
    try:
        scene, _ = HELD.get(config, scene_id, timer, plan_id=plan_id)
        return ScenePlan(plan_pairs(scene, config), scene, dict(timer.seconds), plan_id)
    except BadInputError as e:
        return SceneFailure(e.reason, str(e))


def chunk_task(config: BuildSettings, scene_id: str, plan: ScenePlan, start: int, stop: int):
    """The body of a chunk task: ``(ScoredChunk, seconds per stage)``, or a ``SceneFailure``. The worker keeps
    the scene and the depth maps it reads (:data:`datagen.build.scene.HELD`) for the scene's next task."""
    timer = StageTimer()
    try:
        scene, scorer = HELD.get(config, scene_id, timer, plan.scene, plan.id)
        return score_chunk(scene, plan.plan, scorer, start, stop, _ignore_progress), dict(timer.seconds)
    except BadInputError as e:  # a depth map changed or damaged since the plan
        return SceneFailure(e.reason, str(e))


def write_task(config: BuildSettings, scene_id: str, split: str, out: Path, plan: ScenePlan, *chunks):
    """The body of a scene's write task: ``((scene, statistics or SceneFailure), node id)``. With no
    ``chunks`` it scores the whole plan itself."""
    import ray

    _kill_on_ticket(scene_id)
    node = ray.get_runtime_context().get_node_id()
    timer = StageTimer()
    try:
        failure = next((c for c in chunks if isinstance(c, SceneFailure)), None)
        if failure:
            return (scene_id, failure), node
        timer.add(plan.seconds)
        for _, seconds in chunks:
            timer.add(seconds)
        scene, scorer = HELD.get(config, scene_id, timer, plan.scene, plan.id)
        scored = [chunk for chunk, _ in chunks]
        stats = write_chosen(config, scene, split, out, plan.plan, scored, scorer, timer, _ignore_progress)
        return (scene_id, stats), node
    except BadInputError as e:
        return (scene_id, SceneFailure(e.reason, str(e))), node
    finally:
        HELD.release()  # the scene's last task; a worker that scored a chunk of it drops it at its next scene


def _connect(address: str | None, workers: int) -> bool:
    """Join the cluster at ``address``, or start a local instance with ``workers`` CPUs; reuse a Ray
    this process is connected to already. Returns whether we connected (and so must disconnect)."""
    import ray

    if ray.is_initialized():
        return False
    try:
        with keeping_sigterm_handler():  # ray.init's own ends the driver in sys.exit(15)
            if address:
                ray.init(address=address, logging_level=logging.WARNING)
            else:
                ray.init(num_cpus=max(1, workers), include_dashboard=False, logging_level=logging.WARNING)
    except ConnectionError as e:
        raise ClusterError(f"cannot connect to the Ray cluster at {address or 'a new local instance'}: {e}") from e
    return True


def _largest_node_memory() -> int:
    """The ``memory`` resource of the largest node: a task asking more could never be scheduled."""
    import ray

    return int(max(node["Resources"].get("memory", 0) for node in ray.nodes() if node["Alive"]))


def _cluster_cpus() -> int:
    """The CPUs of the cluster's live nodes."""
    import ray

    return max(1, int(ray.cluster_resources().get("CPU", 1)))


class ChunkPolicy:
    """Which planned scenes have their scoring cut into chunk tasks: those with more than ``score_chunk``
    candidates and more than a CPU's share of the candidates left to score (the planned scenes not yet
    written, and the scenes still to plan counted at the planned scenes' mean).

    A chunk that lands on a worker that does not hold its scene reads that scene's depth maps again (Ray
    does not say which worker runs a task), as much as scoring tens of pairs a view: so a scene is cut
    only where the cut keeps CPUs busy that would otherwise wait, a huge scene among small ones or fewer
    scenes than CPUs, and not where every CPU has whole scenes to build. Cut or not, the output is the same.
    """

    def __init__(self, scenes: int, cpus: int, score_chunk: int):
        self.unplanned, self.cpus, self.score_chunk = scenes, cpus, score_chunk
        self.left: dict[str, int] = {}  # planned scenes not yet written -> candidates

    def planned(self, scene_id: str, candidates: int | None) -> bool:
        """Note a returned plan (``None``: the scene failed); whether to cut it."""
        self.unplanned -= 1
        if candidates is None:
            return False
        self.left[scene_id] = candidates
        mean = sum(self.left.values()) / len(self.left)
        share = (sum(self.left.values()) + self.unplanned * mean) / self.cpus
        return candidates > self.score_chunk and candidates > share

    def written(self, scene_id: str) -> None:
        self.left.pop(scene_id, None)


Report = Callable[[str, str, int, int], None]  # (scene, stage, done, total)


def run_scenes(
    config: BuildSettings,
    jobs: list[tuple[str, str]],
    out: Path,
    workers: int = 1,
    address: str | None = None,
    score_chunk_pairs: int = SCORE_CHUNK,
    report: Report = _ignore_progress,
) -> Iterator[tuple[str, object]]:
    """Yield ``(scene, statistics or SceneFailure)`` for each ``(scene, split)`` of ``jobs`` as its
    write task finishes (in any order); ``report`` hears of each scene's finished chunks. An exception
    raised by a task (a refused file operation) is raised here as itself; a task whose worker was lost
    more than ``MAX_RETRIES`` times raises ``ClusterError``."""
    if not jobs:  # a finished build resumed: no cluster to start
        return
    import ray
    from ray.exceptions import RayError, RayTaskError

    started = _connect(address, workers)
    remote = ray.remote(num_cpus=1, max_retries=MAX_RETRIES, retry_exceptions=False)
    plan_remote, chunk_remote, write_remote = remote(plan_task), remote(chunk_task), remote(write_task)
    try:
        ceiling = _largest_node_memory()
        splits = dict(jobs)
        policy = ChunkPolicy(len(jobs), _cluster_cpus(), score_chunk_pairs)
        plan_options = {"memory": min(WORKER_BYTES, ceiling)}
        # ref -> (kind, scene): what each pending task is
        pending = {plan_remote.options(**plan_options).remote(config, s): ("plan", s) for s, _ in jobs}
        scored: dict[str, list[int]] = {}  # scene -> [chunks finished, chunks]
        try:
            while pending:
                (ref,), _ = ray.wait(list(pending), num_returns=1)
                kind, scene_id = pending.pop(ref)
                try:
                    value = ray.get(ref)
                except RayTaskError as e:
                    raise e.cause from None
                except RayError as e:  # workers lost more than MAX_RETRIES times, a node gone, ...
                    raise ClusterError(f"scene {scene_id}: {kind} task failed on the cluster: {_first_line(e)}") from e
                if kind == "plan":
                    if isinstance(value, SceneFailure):
                        policy.planned(scene_id, None)
                        yield scene_id, value
                        continue
                    cut = policy.planned(scene_id, len(value.plan))
                    chunks = value.plan.chunks(score_chunk_pairs) if cut else []
                    chunk_refs = [
                        chunk_remote.options(memory=min(value.chunk_memory(a, b), ceiling)).remote(
                            config, scene_id, ref, a, b
                        )
                        for a, b in chunks
                    ]
                    pending.update({c: ("chunk", scene_id) for c in chunk_refs})
                    scored[scene_id] = [0, len(chunks)]
                    report(scene_id, "score", 0, len(chunks) or 1)
                    write = write_remote.options(memory=min(value.write_memory(), ceiling))
                    write_ref = write.remote(config, scene_id, splits[scene_id], out, ref, *chunk_refs)
                    pending[write_ref] = ("write", scene_id)
                elif kind == "chunk":
                    scored[scene_id][0] += 1
                    report(scene_id, "score", *scored[scene_id])
                else:
                    policy.written(scene_id)
                    result, node = value
                    logger.info("scene %s ran on node %s", scene_id, node)
                    yield result
        finally:
            for ref in pending:  # interrupted or failed: stop the other tasks
                ray.cancel(ref, force=True)
    finally:
        if started:
            with keeping_sigterm_handler():  # ray.shutdown leaves the default one
                ray.shutdown()


def _first_line(error: Exception) -> str:
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    return lines[0] if lines else type(error).__name__
