"""One scene of a build: load it, choose and score its pairs, write them to its shards and done file.

The half of a build that the local workers (:mod:`datagen.build.local`) and the Ray executor
(:mod:`datagen.build.ray`) share: :func:`scene_task` builds a scene in this process (one local worker); the
pool's workers and Ray's tasks plan, score chunks and write (:func:`write_chosen`) as jobs of their own, each
worker process keeping its last scene in :data:`HELD`.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from datagen import __version__
from datagen.build.samples import StoredViews, pair_sample
from datagen.build.shards import SceneShardWriter, write_scene_done
from datagen.config import BuildSettings
from datagen.errors import BadInputError, logger
from datagen.point_depth import POINTS
from datagen.scene import Scene
from datagen.sources import open_source
from datagen.timing import StageTimer
from datagen.training_pairs.overlap import PairScorer
from datagen.training_pairs.selection import PairPlan, ScoredChunk, Selection, choose_pairs, score_chunk, select_pairs
from oetr.data.records import PairRecord
from oetr.geometry.boxes import scale_stratum

Report = Callable[[str, str, int, int], None]  # (scene, stage, done, total)

SCORE_CHUNK = 500  # candidate pairs per chunk task (about 10 to 30 s of scoring at MegaDepth's sizes)


def build_scene(config: BuildSettings, scene_id: str, split: str, out: Path, report: Report) -> dict:
    """Build one scene into ``out``; returns its statistics (also in ``scenes/<scene>.json``).

    Raises ``BadInputError`` when the scene as a whole cannot be used.
    """
    timer = StageTimer()
    report(scene_id, "load", 0, 1)
    scene = load_scene(config, scene_id, timer)
    scorer = PairScorer(scene.views, config.stride, config.depth_tolerance, timer=timer)
    selection = select_pairs(scene, config, scorer, lambda stage, done, total: report(scene_id, stage, done, total))
    return write_scene(config, scene, split, out, selection, scorer, timer, report)


def load_scene(config: BuildSettings, scene_id: str, timer: StageTimer) -> Scene:
    """The scene as the build's source reads it; raises ``BadInputError``."""
    with timer("load_scene"):
        return open_source(config.source, config.root, **config.source_options).load_scene(scene_id)


def write_scene(
    config: BuildSettings,
    scene: Scene,
    split: str,
    out: Path,
    selection: Selection,
    scorer: PairScorer,
    timer: StageTimer,
    report: Report,
) -> dict:
    """Write the chosen pairs of ``selection`` to the scene's shards and its done file; returns its
    statistics. ``scorer`` reads the chosen pairs' depth maps (dense ground truth)."""
    dense = scene.has_dense_depth
    pair_skips, bad_views, chosen = selection.skips, dict(selection.bad_views), selection.pairs
    stored = StoredViews(scene, config, timer)
    records: list[PairRecord] = []
    with SceneShardWriter(out, split, scene.id, config.shard_size) as writer:
        for n, pair in enumerate(chosen):
            if n % 8 == 0:
                report(scene.id, "write", n, len(chosen))
            try:
                record, files = pair_sample(scene, stored, scorer if dense else None, config, split, pair)
            except BadInputError as e:
                pair_skips.add(e.reason)
                bad_views[str(e.path)] = e.reason
                continue
            with timer("write_shards"):
                writer.write(record, files)
            records.append(record)
        shards = writer.close()
    report(scene.id, "done", len(chosen), len(chosen))
    for path, reason in sorted(bad_views.items()):
        logger.warning("skipped view %s (%s): its pairs were dropped", path, reason)
    stats = {
        "scene": scene.id,
        "split": split,
        "gt": _gt_kind(scene),
        "views": len(scene.views),
        "views_skipped": scene.skipped.as_dict(),
        "bad_views": len(bad_views),
        "candidates": selection.candidates,
        "candidate_method": selection.candidate_method,
        "scored": selection.scored,
        "in_range": selection.in_range,
        "pairs": len(records),
        "pairs_skipped": pair_skips.as_dict(),
        "strata": dict(Counter(scale_stratum(r.scale_ratio) for r in records)),
        "shards": shards,
        "seconds": timer.as_dict(),
        "version": __version__,  # per scene: a resumed build may hold scenes of several versions
    }
    write_scene_done(out, scene.id, stats, records, writer.digests)
    return stats


def _gt_kind(scene: Scene) -> str:
    """How a scene's pairs are labelled: ``"dense"`` (depth maps), ``"points"`` (depth interpolated from SfM
    points) or ``"sparse"`` (covisible points)."""
    if not scene.has_dense_depth:
        return "sparse"
    return POINTS if any(v.depth_format == POINTS for v in scene.views) else "dense"


def write_chosen(
    config: BuildSettings,
    scene: Scene,
    split: str,
    out: Path,
    plan: PairPlan,
    chunks: list[ScoredChunk],
    scorer: PairScorer,
    timer: StageTimer,
    report: Report,
) -> dict:
    """Choose the scene's pairs from the scored ``chunks`` of ``plan`` (none: score the whole plan here) and
    write them (:func:`write_scene`); returns the scene's statistics."""
    if not chunks:
        chunks = [score_chunk(scene, plan, scorer, 0, len(plan), lambda *step: report(scene.id, *step))]
    selection = choose_pairs(scene.id, config, plan, chunks)
    return write_scene(config, scene, split, out, selection, scorer, timer, report)


class HeldScene:
    """A worker's last scene and its scorer (with the depth maps read so far), for its next job of that scene."""

    def __init__(self) -> None:
        self.key: tuple[BuildSettings, str, str] | None = None
        self.scene: Scene | None = None
        self.scorer: PairScorer | None = None

    def get(
        self, config: BuildSettings, scene_id: str, timer: StageTimer, loaded: Scene | None = None, plan_id: str = ""
    ) -> tuple[Scene, PairScorer]:
        """The scene: held, else ``loaded``, else loaded here; its scorer adds its seconds to ``timer``.
        ``plan_id``: which plan of the scene the job belongs to, where workers outlive a build (Ray's).
        Raises ``BadInputError``."""
        key = (config, scene_id, plan_id)
        if self.key != key:
            self.key = self.scene = self.scorer = None  # the last scene's depth maps go before these are read
            self.scene = loaded or load_scene(config, scene_id, timer)
            self.scorer = PairScorer(self.scene.views, config.stride, config.depth_tolerance)
            self.key = key
        self.scorer.timer = timer
        return self.scene, self.scorer

    def release(self) -> None:
        """Hold nothing (after a scene's last job)."""
        self.key = self.scene = self.scorer = None


HELD = HeldScene()  # a worker process's, one scene at a time (local pool and Ray tasks alike)


@dataclass(frozen=True)
class SceneFailure:
    """A scene that could not be built: ``reason`` a short key for the manifest, ``message`` says why."""

    reason: str
    message: str


def scene_task(
    config: BuildSettings, scene_id: str, split: str, out: Path, report: Report
) -> tuple[str, dict | SceneFailure]:
    """One scene, built in this process from start to end: its statistics, or why it could not be built."""
    try:
        return scene_id, build_scene(config, scene_id, split, out, report)
    except BadInputError as e:
        return scene_id, SceneFailure(e.reason, str(e))
