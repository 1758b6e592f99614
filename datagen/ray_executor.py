"""``datagen build --executor ray``: a build's scenes as Ray tasks, on a local instance or a cluster.

Each scene is one task that runs :func:`datagen.build.scene_task` in a Ray worker and writes into the
shared output folder exactly as a local worker does, so the output is byte-identical to a local build.
A scene that fails for its data comes back as a ``SceneFailure`` result, not an exception, so Ray does
not retry it; a worker lost to the cluster (killed, out of memory, node gone) is retried by Ray
(``MAX_RETRIES``), and the retry builds the scene from scratch (``SceneShardWriter`` clears the work
folder of the attempt that died). Ray is an optional extra: it is imported here, inside functions only.
"""

from __future__ import annotations

import importlib.util
import logging
import os
from collections.abc import Iterator
from pathlib import Path

from datagen.build_config import BuildConfig
from datagen.errors import BadInputError, logger
from datagen.sources import open_source

MISSING = '--executor ray needs Ray: pip install "oetr[ray]"'
MAX_RETRIES = 3
# Test hook: a folder of "kill tickets". A task whose scene has a ticket there takes it and kills its
# own worker process, as a cluster losing the worker would (see tests/test_build_ray.py).
KILL_TICKETS = "OETR_RAY_KILL_TICKETS"

# Memory a task declares: the worker's own (interpreter, numpy, open3d, cv2), plus the scene's caches
# (depth maps up to the scorer's 1 GiB, JPEGs up to 512 MiB) and a pair in flight at full resolution.
WORKER_BYTES = 1 << 30
DEPTH_CACHE_BYTES, IMAGE_CACHE_BYTES = 1 << 30, 1 << 29


def ray_available() -> bool:
    """Whether Ray can be imported (without importing it)."""
    return importlib.util.find_spec("ray") is not None


def scene_memory(config: BuildConfig, scene_id: str) -> int:
    """Bytes of memory one scene's task is estimated to need, from its image and depth sizes."""
    try:
        views = open_source(config.source, config.root, **config.source_options).load_scene(scene_id).views
    except BadInputError:  # the task itself will fail the same way, and report it; it needs little
        return WORKER_BYTES
    pixels = [view.camera.width * view.camera.height for view in views]
    depths = min(sum(4 * p for p in pixels), DEPTH_CACHE_BYTES)  # float32 maps
    jpegs = min(sum(p // 4 for p in pixels), IMAGE_CACHE_BYTES)  # compressed RGB, generously
    pair = 2 * max(pixels, default=0) * (3 + 4 + 16)  # decoded RGB, depth, and the scorer's float64 grids
    return WORKER_BYTES + depths + jpegs + pair


def _kill_on_ticket(scene_id: str) -> None:
    tickets = os.environ.get(KILL_TICKETS)
    if not tickets:
        return
    try:
        os.unlink(Path(tickets) / scene_id)  # only one attempt can take the ticket
    except FileNotFoundError:
        return
    os._exit(1)


def _ignore_progress(scene: str, stage: str, done: int, total: int) -> None:
    """Progress within a scene stays in the worker: the driver's bar counts finished tasks."""


def scene_in_worker(config: BuildConfig, scene_id: str, split: str, out: Path):
    """The body of a scene's Ray task: ``scene_task`` without progress messages, and the id of the node
    it ran on (logged by the driver: where each scene went)."""
    import ray

    from datagen.build import scene_task

    _kill_on_ticket(scene_id)
    return scene_task(config, scene_id, split, out, _ignore_progress), ray.get_runtime_context().get_node_id()


def _connect(address: str | None, workers: int) -> bool:
    """Join the cluster at ``address``, or start a local instance with ``workers`` CPUs; reuse a Ray
    this process is connected to already. Returns whether we connected (and so must disconnect)."""
    import ray

    if ray.is_initialized():
        return False
    if address:
        ray.init(address=address, logging_level=logging.WARNING)
    else:
        ray.init(num_cpus=max(1, workers), include_dashboard=False, logging_level=logging.WARNING)
    return True


def _largest_node_memory() -> int:
    """The ``memory`` resource of the largest node: a task asking more could never be scheduled."""
    import ray

    return int(max(node["Resources"].get("memory", 0) for node in ray.nodes() if node["Alive"]))


def run_scenes(
    config: BuildConfig, jobs: list[tuple[str, str]], out: Path, workers: int = 1, address: str | None = None
) -> Iterator[tuple[str, object]]:
    """Yield ``scene_task``'s ``(scene, result)`` for each ``(scene, split)`` of ``jobs`` as its task
    finishes (in any order). An exception raised by a task (a refused file operation) is raised here
    as itself; a task whose worker was lost more than ``MAX_RETRIES`` times raises Ray's error."""
    if not jobs:  # a finished build resumed: no cluster to start
        return
    import ray
    from ray.exceptions import RayTaskError

    started = _connect(address, workers)
    try:
        task = ray.remote(num_cpus=1, max_retries=MAX_RETRIES, retry_exceptions=False)(scene_in_worker)
        ceiling = _largest_node_memory()
        pending = [
            task.options(memory=min(scene_memory(config, scene_id), ceiling)).remote(config, scene_id, split, out)
            for scene_id, split in jobs
        ]
        try:
            while pending:
                (finished,), pending = ray.wait(pending, num_returns=1)
                try:
                    result, node = ray.get(finished)
                except RayTaskError as e:
                    raise e.cause from None
                logger.info("scene %s ran on node %s", result[0], node)
                yield result
        finally:
            for ref in pending:  # interrupted or failed: stop the other scenes' tasks
                ray.cancel(ref, force=True)
    finally:
        if started:
            ray.shutdown()
