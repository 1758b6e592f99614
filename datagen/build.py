"""``datagen build``: scenes -> candidate pairs -> ground-truth overlap -> sampled pairs -> shards.

Per scene (independent, so scenes run in parallel and a scene's result does not depend on the
others): load the scene; find candidate pairs from covisible sparse points; pre-sample candidates
by their proxy overlap; score them (dense depth reprojection, or sparse points); keep pairs whose
overlap lies in the range and whose boxes are not degenerate; sample them balanced over overlap
bins; write the images, reduced depth and records to shards; write the scene's done file.
A bad view or pair is skipped and counted; a bad scene is skipped and counted; nothing written is
lost, and a re-run with the same configuration resumes where the last one stopped.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import shutil
from collections import Counter, OrderedDict
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from datagen import __version__
from datagen.covisibility import candidate_pairs
from datagen.errors import BadInputError, SkipCounter, logger
from datagen.overlap import Overlap, PairScorer, sparse_overlap
from datagen.processes import set_parent_death_signal
from datagen.progress import ProgressBoard
from datagen.sampling import balanced_sample, overlap_edges, scene_rng
from datagen.scene import Scene, select_scenes
from datagen.shards import (
    SCENES_DIR,
    WORK_DIR,
    SceneShardWriter,
    npy_bytes,
    read_scene_done,
    write_atomic,
    write_scene_done,
)
from datagen.sources import open_source
from datagen.splits import assign_splits, default_exclusion, default_val_scenes
from datagen.timing import StageTimer
from oetr.boxes import box_size, scale_ratio, scale_stratum
from oetr.geometry import relative_pose
from oetr.records import DEPTH_FIELDS, IMAGE_FIELDS, PairRecord

Report = Callable[[str, str, int, int], None]
PRESAMPLE_BINS = 10
FLOAT16_HEADROOM = 32768.0  # stored depth stays below this (float16 max is 65504)


@dataclass
class BuildConfig:
    """Everything that determines a build's output (``build.json`` holds it).

    Attributes:
        source, root, source_options, scenes: what to read (see ``datagen.sources``).
        min_overlap, max_overlap, overlap_bins: pairs kept and the bins they are balanced over.
        pairs_per_scene: at most this many pairs per scene (0: no limit).
        candidates_per_pair: dense-score at most this many candidates per pair to keep.
        min_covisible: a candidate pair shares at least this many sparse points.
        seed: master seed (with the scene id, seeds every random choice of the scene).
        exclude: ``"imc2021"`` or ``"none"``; default: imc2021 for MegaDepth, none otherwise.
        val_scenes: scenes of the ``val`` split; default: 0015/0022 (MegaDepth), the last
            scene (synthetic), none (COLMAP).
        max_size: long side of the stored images (never upscaled; ``None`` keeps the size).
        depth_size: long side of the stored depth maps (for exact labels after augmentation).
        stride: labelling grid stride in pixels (``None``: about 200 samples on the long side).
        depth_tolerance: relative depth tolerance of the visibility test.
        min_box: boxes narrower or shorter than this (source pixels) are degenerate.
        jpeg_quality, shard_size: encoding quality, samples per shard.
    """

    source: str
    root: str
    source_options: dict = field(default_factory=dict)
    scenes: list[str] | None = None
    min_overlap: float = 0.1
    max_overlap: float = 0.7
    overlap_bins: int = 6
    pairs_per_scene: int = 200
    candidates_per_pair: float = 4.0
    min_covisible: int = 10
    seed: int = 0
    exclude: str | None = None
    val_scenes: list[str] | None = None
    max_size: int | None = None
    depth_size: int = 256
    stride: int | None = None
    depth_tolerance: float = 0.02
    min_box: float = 8.0
    jpeg_quality: int = 95
    shard_size: int = 500

    def to_json(self) -> dict:
        return json.loads(json.dumps(asdict(self)))


# --------------------------------------------------------------------------------------------------
# One scene


class StoredViews:
    """The images and depth maps of a scene's views as they go into the shards, encoded once each.

    Images are resized to ``max_size`` (long side, aspect kept, never upscaled) and JPEG-encoded
    with cv2; depth maps are reduced to ``depth_size`` by nearest sampling and stored as float16.
    """

    def __init__(self, scene: Scene, config: BuildConfig, timer: StageTimer, cache_bytes: int = 1 << 29):
        self.scene, self.config, self.timer = scene, config, timer
        self.cache_bytes = cache_bytes
        self._images: OrderedDict[int, tuple[bytes, tuple[int, int]]] = OrderedDict()
        self._bad: dict[int, BadInputError] = {}

    def stored_size(self, i: int) -> tuple[int, int]:
        w, h = self.scene.views[i].size
        s = min(1.0, self.config.max_size / max(w, h)) if self.config.max_size else 1.0
        return max(1, round(w * s)), max(1, round(h * s))

    def image(self, i: int) -> bytes:
        if i in self._bad:
            raise self._bad[i]
        if i in self._images:
            self._images.move_to_end(i)
            return self._images[i][0]
        try:
            with self.timer("read_images"):
                rgb = self.scene.views[i].load_image()
        except BadInputError as e:
            self._bad[i] = e
            raise
        with self.timer("encode_images"):
            size = self.stored_size(i)
            if size != (rgb.shape[1], rgb.shape[0]):
                rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
            ok, data = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, self.config.jpeg_quality])
        if not ok:
            raise BadInputError(self.scene.views[i].image_path, "cannot encode the image as JPEG", "encode-failed")
        encoded = data.tobytes()
        self._images[i] = (encoded, size)
        while sum(len(b) for b, _ in self._images.values()) > self.cache_bytes and len(self._images) > 2:
            self._images.popitem(last=False)
        return encoded

    def depth(self, i: int, depth: np.ndarray) -> tuple[bytes, list[int], float]:
        """Reduced float16 depth (npy bytes), its ``[Wd, Hd]`` and its unit (see ``schema``)."""
        with self.timer("encode_depth"):
            h, w = depth.shape
            s = min(1.0, self.config.depth_size / max(w, h))
            wd, hd = max(1, round(w * s)), max(1, round(h * s))
            # Nearest sampling (never averaging across depth edges): reduced pixel centre -> source pixel.
            cols = np.minimum(((np.arange(wd) + 0.5) * w / wd).astype(np.int64), w - 1)
            rows = np.minimum(((np.arange(hd) + 0.5) * h / hd).astype(np.int64), h - 1)
            reduced = depth[np.ix_(rows, cols)]
            peak = float(reduced.max()) if reduced.size else 1.0
            unit = 2.0 ** math.ceil(math.log2(peak / FLOAT16_HEADROOM)) if peak > 0 else 1.0
            return npy_bytes((reduced / unit).astype(np.float16)), [wd, hd], unit


def _scaled_K(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics after resizing by ``(sx, sy)``: exact with the corner-origin pixel convention."""
    return np.diag([sx, sy, 1.0]) @ K


def _key_prefix(scene_id: str) -> str:
    return scene_id.replace(".", "_")  # webdataset splits a sample's file names at the first dot


def _key(scene_id: str, i: int, j: int) -> str:
    return f"{_key_prefix(scene_id)}__{i}__{j}"


def _check_keys_are_unique(scene_ids: list[str], root: Path) -> None:
    """Refuse scene ids that would give the same sample keys (``0008.0`` and ``0008_0``)."""
    by_prefix: dict[str, list[str]] = {}
    for scene_id in scene_ids:
        by_prefix.setdefault(_key_prefix(scene_id), []).append(scene_id)
    clashes = [" and ".join(ids) for ids in by_prefix.values() if len(ids) > 1]
    if clashes:
        raise BadInputError(
            root,
            f"scenes {'; '.join(clashes)} would share sample keys ('.' becomes '_'); select one with --scenes",
            "key-clash",
        )


def _record_path(path: Path, root: Path) -> str:
    """``path`` relative to ``root`` when it lies under it, else absolute (e.g. ``--image-dir /abs``)."""
    return path.relative_to(root).as_posix() if path.is_relative_to(root) else path.as_posix()


def _round(values, digits: int = 4) -> list:
    return [round(float(v), digits) for v in values]


def build_scene(config: BuildConfig, scene_id: str, split: str, out: Path, report: Report) -> dict:
    """Build one scene into ``out``; returns its statistics (also in ``scenes/<scene>.json``).

    Raises ``BadInputError`` when the scene as a whole cannot be used.
    """
    timer = StageTimer()
    pair_skips = SkipCounter()
    report(scene_id, "load", 0, 1)
    with timer("load_scene"):
        scene = open_source(config.source, config.root, **config.source_options).load_scene(scene_id)
    candidates = candidate_pairs(scene, config.min_covisible, pair_skips)
    dense = scene.has_dense_depth
    pairs, covisible, proxy = candidates.pairs, candidates.covisible, candidates.proxy
    if dense:
        with_depth = np.array([v.has_depth for v in scene.views])
        usable = with_depth[pairs[:, 0]] & with_depth[pairs[:, 1]] if len(pairs) else np.zeros(0, bool)
        pair_skips.add("no-depth", int((~usable).sum()))
        pairs, covisible, proxy = pairs[usable], covisible[usable], proxy[usable]

    limit = config.pairs_per_scene
    if limit and len(pairs) > config.candidates_per_pair * limit:
        chosen = balanced_sample(
            proxy,
            math.ceil(config.candidates_per_pair * limit),
            np.linspace(0, 1, PRESAMPLE_BINS + 1),
            scene_rng(config.seed, scene_id, "presample"),
        )
        pairs, covisible = pairs[chosen], covisible[chosen]

    scorer = PairScorer(scene.views, config.stride, config.depth_tolerance, timer=timer)
    scored: list[tuple[int, int, int, Overlap]] = []
    for n, ((i, j), shared) in enumerate(zip(pairs.tolist(), covisible.tolist(), strict=True)):
        if n % 16 == 0:
            report(scene_id, "score", n, len(pairs))
        try:
            overlap = scorer.score(i, j) if dense else sparse_overlap(scene.views[i], scene.views[j])
        except BadInputError as e:
            pair_skips.add(e.reason)
            continue
        scored.append((i, j, shared, overlap))
    bad_views = {str(e.path): e.reason for e in scorer.bad_views.values()}

    def degenerate(o: Overlap) -> bool:
        return (
            o.box0 is None
            or o.box1 is None
            or bool((box_size(o.box0) < config.min_box).any() or (box_size(o.box1) < config.min_box).any())
        )

    in_range = [s for s in scored if config.min_overlap <= s[3].overlap <= config.max_overlap]
    usable = [s for s in in_range if not degenerate(s[3])]
    pair_skips.add("degenerate-box", len(in_range) - len(usable))
    edges = overlap_edges(config.min_overlap, config.max_overlap, config.overlap_bins)
    keep = balanced_sample(
        np.array([s[3].overlap for s in usable]),
        limit or len(usable),
        edges,
        scene_rng(config.seed, scene_id, "sample"),
    )
    chosen_pairs = [usable[k] for k in keep]

    stored = StoredViews(scene, config, timer)
    records: list[PairRecord] = []
    with SceneShardWriter(out, split, scene_id, config.shard_size) as writer:
        for n, (i, j, shared, overlap) in enumerate(chosen_pairs):
            if n % 8 == 0:
                report(scene_id, "write", n, len(chosen_pairs))
            try:
                record, files = _sample(scene, stored, scorer if dense else None, config, split, i, j, shared, overlap)
            except BadInputError as e:
                pair_skips.add(e.reason)
                bad_views[str(e.path)] = e.reason
                continue
            with timer("write_shards"):
                writer.write(record, files)
            records.append(record)
        shards = writer.close()
    report(scene_id, "done", len(chosen_pairs), len(chosen_pairs))
    for path, reason in sorted(bad_views.items()):
        logger.warning("skipped view %s (%s): its pairs were dropped", path, reason)
    stats = {
        "scene": scene_id,
        "split": split,
        "gt": "dense" if dense else "sparse",
        "views": len(scene.views),
        "views_skipped": scene.skipped.as_dict(),
        "bad_views": len(bad_views),
        "candidates": len(candidates),
        "candidate_method": candidates.method,
        "scored": len(scored),
        "in_range": len(in_range),
        "pairs": len(records),
        "pairs_skipped": pair_skips.as_dict(),
        "strata": dict(Counter(scale_stratum(r.scale_ratio) for r in records)),
        "shards": shards,
        "seconds": timer.as_dict(),
        "version": __version__,  # per scene: a resumed build may hold scenes of several versions
    }
    write_scene_done(out, scene_id, stats, records)
    return stats


def _sample(
    scene: Scene,
    stored: StoredViews,
    scorer: PairScorer | None,
    config: BuildConfig,
    split: str,
    i: int,
    j: int,
    shared: int,
    overlap: Overlap,
) -> tuple[PairRecord, dict[str, bytes]]:
    """The record and shard files of pair ``(i, j)``; raises ``BadInputError`` for a bad image."""
    v0, v1 = scene.views[i], scene.views[j]
    files = {IMAGE_FIELDS[0]: stored.image(i), IMAGE_FIELDS[1]: stored.image(j)}
    (w0, h0), (w1, h1) = stored.stored_size(i), stored.stored_size(j)
    s0 = np.array([w0 / v0.width, h0 / v0.height] * 2)
    s1 = np.array([w1 / v1.width, h1 / v1.height] * 2)
    box0, box1 = overlap.box0 * s0, overlap.box1 * s1
    depth_fields: dict = {}
    if scorer is not None:
        d0, size_d0, unit0 = stored.depth(i, scorer.depth(i))
        d1, size_d1, unit1 = stored.depth(j, scorer.depth(j))
        files[DEPTH_FIELDS[0]], files[DEPTH_FIELDS[1]] = d0, d1
        depth_fields = {"depth_size0": size_d0, "depth_size1": size_d1, "depth_unit0": unit0, "depth_unit1": unit1}
    record = PairRecord(
        key=_key(scene.id, i, j),
        scene=scene.id,
        split=split,
        image0=_record_path(v0.image_path, scene.root),
        image1=_record_path(v1.image_path, scene.root),
        size0=[w0, h0],
        size1=[w1, h1],
        K0=_scaled_K(v0.K, s0[0], s0[1]).tolist(),
        K1=_scaled_K(v1.K, s1[0], s1[1]).tolist(),
        T_0to1=relative_pose(v0.cam_from_world, v1.cam_from_world).tolist(),
        box0=_round(box0),
        box1=_round(box1),
        overlap0=round(overlap.overlap0, 4),
        overlap1=round(overlap.overlap1, 4),
        overlap=round(overlap.overlap, 4),
        scale_ratio=round(float(scale_ratio(box0, box1)), 4),
        gt=overlap.gt,
        covisible_points=int(shared),
        source_size0=list(v0.size),
        source_size1=list(v1.size),
        depth_tolerance=config.depth_tolerance if overlap.gt == "dense" else None,
        stride=max(scorer.stride_of(i), scorer.stride_of(j)) if scorer is not None else None,
        **depth_fields,
    )
    return record, files


# --------------------------------------------------------------------------------------------------
# The whole build


def _scene_task(config: BuildConfig, scene_id: str, split: str, out: Path, messages) -> tuple[str, dict | str]:
    def report(scene: str, stage: str, done: int, total: int) -> None:
        messages.put((scene, stage, done, total))

    try:
        return scene_id, build_scene(config, scene_id, split, out, report)
    except BadInputError as e:
        return scene_id, f"{e.reason}\t{e}"


OWNED = ("train", "val", SCENES_DIR, WORK_DIR, "pairs.jsonl", "manifest.json", "build.json")


def _prepare_out(out: Path, fingerprint: dict, overwrite: bool) -> None:
    """Create ``out``; refuse a different configuration unless ``overwrite`` (then clear ours), and
    warn when the same configuration is resumed by another package version."""
    out.mkdir(parents=True, exist_ok=True)
    build_file = out / "build.json"
    if build_file.is_file():
        previous = json.loads(build_file.read_text())
        if previous.get("config") != fingerprint["config"]:
            if not overwrite:
                changed = sorted(
                    k
                    for k in set(previous.get("config", {})) | set(fingerprint["config"])
                    if previous.get("config", {}).get(k) != fingerprint["config"].get(k)
                )
                raise BadInputError(
                    build_file,
                    f"holds a build with another configuration (differs in: "
                    f"{', '.join(changed)}); pass --overwrite to replace it, or another --out",
                    "config-mismatch",
                )
            for name in OWNED:
                path = out / name
                if path.is_dir():
                    shutil.rmtree(path)
                elif path.exists():
                    path.unlink()
        elif previous.get("version") != fingerprint["version"]:
            # Same configuration, other code: finished scenes are kept, so labels may mix versions.
            logger.warning(
                "%s: resuming a build started by datagen %s with datagen %s; its finished scenes are kept "
                "as they were (pass --overwrite to rebuild them all)",
                build_file,
                previous.get("version"),
                fingerprint["version"],
            )
    write_atomic(build_file, json.dumps(fingerprint, indent=2))


def run_build(
    config: BuildConfig, out: str | Path, workers: int = 1, overwrite: bool = False, progress: bool = True
) -> dict:
    """Build (or resume) ``out``; returns the manifest (also written to ``out/manifest.json``)."""
    out = Path(out)
    try:
        overlap_edges(config.min_overlap, config.max_overlap, config.overlap_bins)
    except ValueError as e:  # checked before any scene is read: each would fail the same way
        raise BadInputError("--min-overlap/--max-overlap/--overlap-bins", str(e), "bad-config") from e
    source = open_source(config.source, config.root, **config.source_options)
    scene_ids = select_scenes(source.scene_ids(), config.scenes, source.root)
    _check_keys_are_unique(scene_ids, source.root)
    config = replace(
        config,
        exclude=config.exclude or default_exclusion(config.source),
        val_scenes=config.val_scenes if config.val_scenes is not None else default_val_scenes(config.source, scene_ids),
    )
    try:
        splits = assign_splits(scene_ids, config.exclude, config.val_scenes)
    except ValueError as e:
        raise BadInputError(source.root, str(e), "bad-splits") from e
    _prepare_out(out, {"config": config.to_json(), "version": __version__}, overwrite)

    results: dict[str, dict] = {}
    failed: dict[str, str] = {}
    todo = []
    for scene_id in scene_ids:
        if splits[scene_id] == "excluded":
            continue
        done = read_scene_done(out, scene_id)
        if done is not None:
            results[scene_id] = done["stats"]
        else:
            todo.append(scene_id)
    if results:
        logger.info("resuming: %d finished scene(s) kept, %d to build", len(results), len(todo))

    board = ProgressBoard(len(todo), enabled=progress)
    try:
        if workers <= 1:
            for scene_id in todo:
                _, result = _scene_task(config, scene_id, splits[scene_id], out, _DirectQueue(board))
                _collect(scene_id, result, results, failed)
                board.scene_done(scene_id)
        else:
            _run_parallel(config, todo, splits, out, workers, board, results, failed)
    finally:
        board.close()
    return _finish(out, config, scene_ids, splits, results, failed)


class _DirectQueue:
    """The single-process stand-in for the workers' message queue."""

    def __init__(self, board: ProgressBoard):
        self.board = board

    def put(self, item) -> None:
        self.board.update(*item)


def _run_parallel(config, todo, splits, out, workers, board, results, failed) -> None:
    context = mp.get_context("spawn")  # fork is unsafe with open3d/BLAS threads
    with (
        context.Manager() as manager,
        ProcessPoolExecutor(workers, mp_context=context, initializer=set_parent_death_signal) as pool,
    ):
        messages = manager.Queue()
        pending = {pool.submit(_scene_task, config, s, splits[s], out, messages) for s in todo}
        while pending:
            board.drain(messages)
            finished, pending = wait(pending, timeout=0, return_when=FIRST_COMPLETED)
            for future in finished:
                scene_id, result = future.result()
                _collect(scene_id, result, results, failed)
                board.scene_done(scene_id)
        board.drain(messages, timeout=0)


def _collect(scene_id: str, result: dict | str, results: dict, failed: dict) -> None:
    if isinstance(result, dict):
        results[scene_id] = result
    else:
        reason, message = result.split("\t", 1)
        failed[scene_id] = reason
        logger.warning("skipped scene %s: %s", scene_id, message)


def _finish(out: Path, config: BuildConfig, scene_ids, splits, results, failed) -> dict:
    """Assemble ``pairs.jsonl`` and ``manifest.json`` from the finished scenes, in scene order."""
    lines = []
    split_info: dict[str, dict] = {}
    for scene_id in scene_ids:
        if scene_id not in results:
            continue
        done = read_scene_done(out, scene_id)
        lines += [PairRecord(**r).to_json() for r in done["records"]]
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
        "strata": {k: strata.get(k, 0) for k in ("[1,2)", "[2,3)", "[3,4)", "[4,inf)")},
        "excluded_scenes": sorted(s for s, split in splits.items() if split == "excluded"),
        "skipped_scenes": dict(sorted(failed.items())),
        "scenes": {s: results[s] for s in scene_ids if s in results},
    }
    write_atomic(out / "manifest.json", json.dumps(manifest, indent=2))
    return manifest
