"""``datagen build``: scenes -> candidate pairs -> ground-truth overlap -> sampled pairs -> shards.

Per scene (independent, so scenes run in parallel and a scene's result does not depend on the
others): load the scene; find candidate pairs from covisible sparse points; pre-sample candidates
by their proxy overlap; score them (dense depth reprojection, or sparse points); keep pairs whose
overlap lies in the range and whose boxes are not degenerate; sample them balanced over overlap
bins; write the images, reduced depth and records to shards; write the scene's done file.
A bad view or pair is skipped and counted; a bad scene is skipped and counted; nothing written is
lost, and a re-run with the same configuration resumes where the last one stopped (a finished scene
whose shards are damaged or missing is built again). The output folder is locked for the whole build.
An output URL (``s3://bucket/prefix``) is built in a local staging folder and published scene by
scene (:mod:`datagen.build.remote`).
"""

from __future__ import annotations

import json
from collections import Counter
from contextlib import closing
from dataclasses import replace
from pathlib import Path

from datagen import __version__
from datagen.build.local import run_local
from datagen.build.lock import BuildLock
from datagen.build.progress import ProgressBoard
from datagen.build.remote import (
    RemoteOutput,
    default_stage,
    fetch_config,
    fetch_scenes,
    is_url,
    local_path,
    publish_scene,
    remote_damage,
)
from datagen.build.samples import key_prefix
from datagen.build.scene import SCORE_CHUNK, SceneFailure, build_scene
from datagen.build.shards import (
    SCENES_DIR,
    WORK_DIR,
    damaged_shards,
    read_scene_done,
    remove_entries,
    scene_done_path,
    write_atomic,
)
from datagen.config import BuildSettings
from datagen.errors import BadInputError, logger
from datagen.scene import select_scenes
from datagen.sources import open_source, source_entry
from datagen.training_pairs.sampling import overlap_edges
from datagen.training_pairs.splits import assign_splits
from oetr.data.records import record_line
from oetr.geometry.boxes import SCALE_STRATUM_NAMES

__all__ = ["BuildSettings", "build_scene", "run_build"]


def _check_keys_are_unique(scene_ids: list[str], root: Path) -> None:
    """Refuse scene ids that would give the same sample keys (``0008.0`` and ``0008_0``)."""
    by_prefix: dict[str, list[str]] = {}
    for scene_id in scene_ids:
        by_prefix.setdefault(key_prefix(scene_id), []).append(scene_id)
    clashes = [" and ".join(ids) for ids in by_prefix.values() if len(ids) > 1]
    if clashes:
        raise BadInputError(
            root,
            f"scenes {'; '.join(clashes)} would share sample keys ('.' becomes '_'); select one with --scenes",
            "key-clash",
        )


# --------------------------------------------------------------------------------------------------
# The whole build


OWNED = ("train", "val", SCENES_DIR, WORK_DIR, "pairs.jsonl", "manifest.json", "build.json")


def _read_build_file(build_file: Path, where: str | None, overwrite: bool) -> dict:
    """The ``{"config": {...}, "version": ...}`` of an earlier build. A file that is not one (garbage, cut
    short) is refused, naming it, unless ``overwrite`` (then it reads as another configuration's)."""
    try:
        previous = json.loads(build_file.read_bytes())
    except ValueError as e:  # not JSON, or not UTF-8
        problem = f"not JSON: {e}"
    except RecursionError:  # hostile nesting
        problem = "nested too deeply"
    else:
        if isinstance(previous, dict) and isinstance(previous.get("config"), dict):
            return previous
        problem = "no 'config' object"
    if overwrite:
        return {}
    raise BadInputError(
        where or build_file,
        f"not a build's configuration file ({problem}); pass --overwrite to replace the build, or another --out",
        "bad-build-file",
    )


def _prepare_out(out: Path, fingerprint: dict, overwrite: bool, where: str | None = None) -> bool:
    """Refuse a different configuration in ``out`` unless ``overwrite`` (then clear ours, and say so),
    and warn when the same configuration is resumed by another package version. ``where`` names the
    build file in messages (the URL's, for a staging folder)."""
    cleared = False
    build_file = out / "build.json"
    if build_file.is_file():
        previous = _read_build_file(build_file, where, overwrite)
        if previous.get("config") != fingerprint["config"]:
            if not overwrite:
                changed = sorted(
                    k
                    for k in set(previous.get("config", {})) | set(fingerprint["config"])
                    if previous.get("config", {}).get(k) != fingerprint["config"].get(k)
                )
                raise BadInputError(
                    where or build_file,
                    f"holds a build with another configuration (differs in: "
                    f"{', '.join(changed)}); pass --overwrite to replace it, or another --out",
                    "config-mismatch",
                )
            remove_entries(out, OWNED)
            cleared = True
        elif previous.get("version") != fingerprint["version"]:
            # Same configuration, other code: finished scenes are kept, so labels may mix versions.
            logger.warning(
                "%s: resuming a build started by datagen %s with datagen %s; its finished scenes are kept "
                "as they were (pass --overwrite to rebuild them all)",
                where or build_file,
                previous.get("version"),
                fingerprint["version"],
            )
    write_atomic(build_file, json.dumps(fingerprint, indent=2))
    return cleared


def run_build(
    config: BuildSettings,
    out: str | Path,
    workers: int = 1,
    overwrite: bool = False,
    progress: bool = True,
    executor: str = "local",
    ray_address: str | None = None,
    stage: str | Path | None = None,
    score_chunk: int | None = None,
) -> dict:
    """Build (or resume) ``out``; returns the manifest (also written to ``out/manifest.json``).

    ``executor`` is ``"local"`` (``workers`` processes here) or ``"ray"`` (tasks on the Ray cluster at
    ``ray_address``, or on a local Ray instance with ``workers`` CPUs); either scores a scene's candidates
    in tasks of at most ``score_chunk`` pairs (one local worker: a scene at a time, unchunked; Ray: only a scene
    past a CPU's share of the candidates left, :class:`datagen.build.ray.ChunkPolicy`). The output is the same.
    ``out`` may be a URL fsspec reaches: the build is made in ``stage`` (default: one folder per URL in
    the user's cache) and published there scene by scene, the manifest last.
    """
    remote = RemoteOutput(out) if is_url(out) else None
    out = Path(stage or default_stage(remote.url)) if remote else local_path(out)
    try:
        overlap_edges(config.min_overlap, config.max_overlap, config.overlap_bins)
    except ValueError as e:  # checked before any scene is read: each would fail the same way
        raise BadInputError("--min-overlap/--max-overlap/--overlap-bins", str(e), "bad-config") from e
    config, scene_ids, splits = _scenes_and_splits(config)
    built = [s for s in scene_ids if splits[s] != "excluded"]
    out.mkdir(parents=True, exist_ok=True)
    with BuildLock(out) as lock:
        published = None  # with a URL: its objects and their sizes, listed once before building
        if remote:
            fetch_config(remote, out, OWNED)
        fingerprint = {"config": config.to_json(), "version": __version__}
        cleared = _prepare_out(out, fingerprint, overwrite, f"{remote.url}/build.json" if remote else None)
        if remote:
            if cleared:
                remote.remove(OWNED)
            remote.put_atomic(out / "build.json", "build.json")
            published = remote.object_sizes()
            fetch_scenes(remote, out, built, published)
        results, rebuilt = _finished_scenes(out, built, published)
        todo = [s for s in built if s not in results]
        if results:
            logger.info("resuming: %d finished scene(s) kept, %d to build", len(results), len(todo))
        if remote:
            for scene_id in results:  # finished here by an earlier run, maybe killed before it published them
                publish_scene(remote, out, scene_id, published)
        failed: dict[str, str] = {}
        board = ProgressBoard(len(todo), enabled=progress)

        def finished(scene_id: str, result: dict | SceneFailure) -> None:
            _collect(scene_id, result, results, failed)
            if remote and not isinstance(result, SceneFailure):
                publish_scene(remote, out, scene_id)
            board.scene_done(scene_id)

        try:
            jobs, chunk = [(s, splits[s]) for s in todo], score_chunk or SCORE_CHUNK
            if executor == "ray":
                from datagen.build.ray import run_scenes

                scenes = run_scenes(config, jobs, out, workers, ray_address, chunk, board.update)
            else:
                scenes = run_local(config, jobs, out, workers, chunk, board.update, (lock.fileno(),))
            with closing(scenes):  # stopped now, not when collected, if ``finished`` raises
                for scene_id, result in scenes:
                    finished(scene_id, result)
        finally:
            board.close()
        manifest = _finish(out, config, scene_ids, splits, results, failed, rebuilt)
        if remote:
            remote.put_atomic(out / "pairs.jsonl", "pairs.jsonl")
            remote.put_atomic(out / "manifest.json", "manifest.json")  # last: a reader trusts what it lists
        return manifest


def _scenes_and_splits(config: BuildSettings) -> tuple[BuildSettings, list[str], dict[str, str]]:
    """The config with its source's split defaults filled in, the scenes it selects, and each one's split."""
    source = open_source(config.source, config.root, **config.source_options)
    scene_ids = select_scenes(source.scene_ids(), config.scenes, source.root)
    _check_keys_are_unique(scene_ids, source.root)
    entry = source_entry(config.source)
    config = replace(
        config,
        exclude=config.exclude or entry.exclusion,
        val_scenes=config.val_scenes if config.val_scenes is not None else entry.val_scenes(scene_ids),
    )
    try:
        return config, scene_ids, assign_splits(scene_ids, config.exclude, config.val_scenes)
    except ValueError as e:
        raise BadInputError(source.root, str(e), "bad-splits") from e


def _finished_scenes(
    out: Path, scene_ids: list[str], published: dict[str, int] | None = None
) -> tuple[dict[str, dict], dict[str, dict[str, str]]]:
    """The statistics of the scenes finished by an earlier run whose shards are intact, and the scenes
    to build again because a shard is missing or damaged (scene -> shard -> what is wrong). Their done
    files are removed, so that an interruption now cannot make them look finished. With ``published``
    (a URL's objects and sizes), a shard absent from the staging folder is checked at the URL."""
    results, rebuilt = {}, {}
    for scene_id in scene_ids:
        done = read_scene_done(out, scene_id)
        if done is None:
            continue
        damaged = damaged_shards(out, done)
        if published is not None:
            damaged = remote_damage(done, damaged, published)
        if damaged:
            logger.warning(
                "scene %s: %s; building it again",
                scene_id,
                ", ".join(f"{name} ({problem})" for name, problem in sorted(damaged.items())),
            )
            rebuilt[scene_id] = damaged
            scene_done_path(out, scene_id).unlink()
        else:
            results[scene_id] = done["stats"]
    return results, rebuilt


def _collect(scene_id: str, result: dict | SceneFailure, results: dict, failed: dict) -> None:
    if isinstance(result, SceneFailure):
        failed[scene_id] = result.reason
        logger.warning("skipped scene %s: %s", scene_id, result.message)
    else:
        results[scene_id] = result


def _finish(out: Path, config: BuildSettings, scene_ids, splits, results, failed, rebuilt) -> dict:
    """Assemble ``pairs.jsonl`` and ``manifest.json`` from the finished scenes, in scene order."""
    lines = []
    split_info: dict[str, dict] = {}
    for scene_id in scene_ids:
        if scene_id not in results:
            continue
        done = read_scene_done(out, scene_id)
        lines += [record_line(r) for r in done["records"]]
        stats = results[scene_id]
        info = split_info.setdefault(stats["split"], {"shards": [], "pairs": 0, "scenes": []})
        info["shards"] += stats["shards"]
        info["pairs"] += stats["pairs"]
        info["scenes"].append(scene_id)
    write_atomic(out / "pairs.jsonl", "".join(line + "\n" for line in lines))
    strata = Counter()
    for stats in results.values():
        strata.update(stats["strata"])
    manifest = {
        "version": __version__,
        "config": config.to_json(),
        "seed": config.seed,
        "splits": split_info,
        "pairs": len(lines),
        "strata": {k: strata.get(k, 0) for k in SCALE_STRATUM_NAMES},
        "excluded_scenes": sorted(s for s, split in splits.items() if split == "excluded"),
        "skipped_scenes": dict(sorted(failed.items())),
        "rebuilt_scenes": dict(sorted(rebuilt.items())),  # by this run, because a shard was missing or damaged
        "scenes": {s: results[s] for s in scene_ids if s in results},
    }
    write_atomic(out / "manifest.json", json.dumps(manifest, indent=2))
    return manifest
