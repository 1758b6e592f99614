"""``datagen reconstruct``: every photo collection of a folder reconstructed, resumable scene by scene.

The output folder::

    OUT/reconstruct.json          the settings (SfMSettings without the folder and scene list) and the version
    OUT/scenes/<scene>.json       a finished scene's result (its done file: datagen.photos.scene.SceneResult)
    OUT/sfm/<scene>/              its work: pairs.txt, match/, database.db, sparse/0 ..., reconstruction.json
    OUT/workspaces/<scene>/       the COLMAP workspace of a scene that passed the quality gate (images/, sparse/)
    OUT/report.json, report.md    every scene's result, side by side (datagen.photos.report)

Scenes run one after the other in this process (``workers`` 1), in ``workers`` local processes
(:class:`datagen.workers.pool.WorkerPool`), or as Ray tasks (``executor="ray"``), each with its share of the
CPUs for pycolmap's verification and mapping. A scene's done file is written when it finishes, so a build
that is interrupted, killed or fails resumes with the same command, re-running only unfinished scenes (and,
within one, only the steps whose output is not complete). Other settings into the same folder are refused
unless ``overwrite``, which clears the folder's scenes first. One run at a time per folder (a lock).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from collections.abc import Iterator
from pathlib import Path

from tqdm import tqdm

from datagen import __version__
from datagen.build.lock import BuildLock
from datagen.errors import BadInputError, ClusterError
from datagen.photos.collections import find_collections
from datagen.photos.config import SfMSettings
from datagen.photos.report import write_report
from datagen.photos.scene import SceneResult, reconstruct_scene
from oetr.utils.files import write_text_atomically
from oetr.utils.signals import keeping_sigterm_handler

logger = logging.getLogger("datagen.photos")
SETTINGS_FILE = "reconstruct.json"
TARGET = "datagen.photos.run:scene_job"


def scene_job(config: dict, scene: str, images_dir: str, out: str, threads: int, report=None) -> dict:
    """One scene in a worker (plain arguments that pickle): its result, or a failed one naming bad input."""
    try:
        return reconstruct_scene(SfMSettings(**config), scene, Path(images_dir), Path(out), threads, report)
    except BadInputError as e:  # the scene's data: recorded, not retried, the other scenes go on
        return {"scene": scene, "error": str(e)}


def _prepare(out: Path, config: SfMSettings, overwrite: bool) -> None:
    """Refuse another configuration's folder (unless ``overwrite``, which clears it); record ours."""
    settings_file = out / SETTINGS_FILE
    wanted = {"settings": config.scene_settings(), "version": __version__}
    if settings_file.is_file():
        try:
            before = json.loads(settings_file.read_text())["settings"]
        except (ValueError, KeyError, TypeError) as e:
            if not overwrite:
                raise BadInputError(settings_file, "not a reconstruct.json datagen writes (--overwrite)", "bad") from e
            before = None
        if before != wanted["settings"]:
            if not overwrite:
                changed = sorted(k for k in wanted["settings"] if (before or {}).get(k) != wanted["settings"][k])
                raise BadInputError(
                    out, f"reconstructed with other settings ({', '.join(changed)}); --overwrite replaces it", "config"
                )
            for sub in ("scenes", "sfm", "workspaces"):
                shutil.rmtree(out / sub, ignore_errors=True)
    write_text_atomically(settings_file, json.dumps(wanted, indent=1) + "\n")


def _finished(out: Path, scenes: list[str], settings: dict) -> dict[str, dict]:
    """Results of scenes finished before with these settings (a passing one with its workspace still there)."""
    done = {}
    for scene in scenes:
        try:
            result = json.loads((out / "scenes" / f"{scene}.json").read_text())
        except (OSError, ValueError):
            continue
        if result.get("settings") != settings:
            continue
        if result.get("passed") and not (out / result.get("workspace", "") / "sparse").is_dir():
            continue
        done[scene] = result
    return done


def _threads(workers: int) -> int:
    return max(1, (os.cpu_count() or 1) // max(1, workers))


def _run_here(config: SfMSettings, jobs: list[tuple[str, Path]], out: Path, bar: tqdm, progress: bool) -> Iterator:
    """The scenes one after the other in this process, with a progress bar over each one's pairs."""
    for scene, images in jobs:
        try:
            result = reconstruct_scene(config, scene, images, out, -1, _step(bar), progress=progress)
        except BadInputError as e:
            result = {"scene": scene, "error": str(e)}
        yield scene, result


def _step(bar: tqdm):
    return lambda scene, step: bar.set_postfix_str(f"{scene}: {step}")


def _run_local(config: SfMSettings, jobs, out: Path, workers: int, bar: tqdm, lock_fd: int) -> Iterator:
    from datagen.workers.pool import WorkerPool

    threads = _threads(workers)
    with WorkerPool(min(workers, len(jobs)), TARGET, keep_fds=(lock_fd,)) as pool:
        sent = [(config.to_json(), scene, str(images), str(out), threads) for scene, images in jobs]
        for job, result in pool.run(sent, _step(bar)):
            yield job[1], result


def _run_ray(config: SfMSettings, jobs, out: Path, workers: int, address: str | None) -> Iterator:
    """Each scene a Ray task (on the cluster at ``address``, or a local instance of ``workers`` CPUs), of the CPUs
    a scene gets when the cluster's are shared among the scenes (at least one); the output folder must be one
    path every node sees. A worker lost to the cluster is retried as a build's are."""
    import ray
    from ray.exceptions import RayError, RayTaskError

    from datagen.build.ray import MAX_RETRIES, _connect

    started = _connect(address, workers)
    try:
        threads = max(1, int(ray.cluster_resources().get("CPU", 1)) // len(jobs))
        task = ray.remote(num_cpus=threads, max_retries=MAX_RETRIES, retry_exceptions=False)(scene_job)
        pending = {task.remote(config.to_json(), s, str(i), str(out), threads): s for s, i in jobs}
        try:
            while pending:
                (ref,), _ = ray.wait(list(pending), num_returns=1)
                scene = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except RayTaskError as e:
                    raise e.cause from None
                except RayError as e:
                    raise ClusterError(f"scene {scene}: its task failed on the cluster ({type(e).__name__})") from e
                yield scene, result
        finally:
            for ref in pending:
                ray.cancel(ref, force=True)
    finally:
        if started:
            with keeping_sigterm_handler():  # ray.shutdown leaves the default one
                ray.shutdown()


def run_reconstruct(
    config: SfMSettings,
    out: str | Path,
    workers: int = 1,
    executor: str = "local",
    ray_address: str | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> dict:
    """Reconstruct (or resume) every selected collection of ``config.photos`` into ``out``; returns the report
    (also ``out/report.json`` and ``out/report.md``), of every scene finished in ``out`` (selected this time or not).

    Raises:
        BadInputError: no collections, an unknown scene, another configuration's folder.
        OSError: a file that cannot be written, naming it.
        ClusterError: a Ray task lost more often than Ray retries it.
    """
    out = Path(out)
    collections = find_collections(config.photos)
    scenes = list(collections)
    if config.scenes:
        unknown = sorted(set(config.scenes) - set(collections))
        if unknown:
            raise BadInputError(config.photos, f"no collection named {', '.join(unknown)}", "unknown-scene")
        scenes = [s for s in scenes if s in config.scenes]
    out.mkdir(parents=True, exist_ok=True)
    with BuildLock(out) as lock:
        _prepare(out, config, overwrite)
        results = _finished(out, scenes, config.scene_settings())
        todo = [(s, collections[s]) for s in scenes if s not in results]
        if results:
            logger.warning("resuming: %d finished scene(s) kept, %d to reconstruct", len(results), len(todo))
        errors: dict[str, str] = {}
        (out / "scenes").mkdir(exist_ok=True)
        with tqdm(total=len(todo), desc="scenes", unit="scene", disable=not progress or not todo) as bar:
            if executor == "ray" and todo:
                finished = _run_ray(config, todo, out, workers, ray_address)
            elif workers > 1 and len(todo) > 1:
                finished = _run_local(config, todo, out, workers, bar, lock.fileno())
            else:
                finished = _run_here(config, todo, out, bar, progress)
            for scene, result in finished:
                if "error" in result:
                    errors[scene] = result["error"]
                    logger.warning("scene %s: %s", scene, result["error"])
                else:
                    write_text_atomically(out / "scenes" / f"{scene}.json", json.dumps(result, indent=1) + "\n")
                    results[scene] = result
                bar.update()
        # The folder's report holds every scene finished in it, not only the ones selected this time.
        results = {**_finished(out, list(collections), config.scene_settings()), **results}
        ordered = [SceneResult(**results[s]) for s in collections if s in results]
        return write_report(out, config, ordered, errors)
