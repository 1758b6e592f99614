"""Which pairs of a scene a build keeps: candidates, pre-sampling, scoring, range and box checks, balanced sampling.

A function of the scene and the configuration alone (seeded by the configuration's seed and the
scene id), apart from writing anything: :func:`select_pairs` returns the chosen pairs with their
ground truth and the counts that describe how they were chosen. It is three steps, so that a huge
scene's scoring can be spread over workers or a cluster (:mod:`datagen.build.local`,
:mod:`datagen.build.ray`): :func:`plan_pairs` (the candidates to score, cut by :meth:`PairPlan.chunks`),
:func:`score_chunk` (any slice of them, anywhere) and :func:`choose_pairs` (from the chunks, in order).
The chosen pairs do not depend on how the plan was cut into chunks.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from datagen.config import BuildSettings
from datagen.errors import BadInputError, SkipCounter
from datagen.scene import Scene
from datagen.training_pairs.covisibility import candidate_pairs
from datagen.training_pairs.overlap import Overlap, PairScorer, sparse_overlap
from datagen.training_pairs.sampling import balanced_sample, overlap_edges, scene_rng
from oetr.geometry.boxes import box_size

PRESAMPLE_BINS = 10
Progress = Callable[[str, int, int], None]  # (stage, done, total)


@dataclass(frozen=True)
class ScoredPair:
    """Views ``i < j`` of the scene, the sparse points they share (0 when unknown) and their ground truth."""

    i: int
    j: int
    covisible: int
    overlap: Overlap


@dataclass
class Selection:
    """The pairs a scene keeps and how they were chosen.

    Attributes:
        pairs: the chosen pairs, in sampling order.
        candidates, candidate_method: candidate pairs found, and how (``sparse-points``, ``frustum``).
        scored: candidates whose overlap was computed; in_range: those in the overlap range.
        skips: pairs dropped, counted by reason (no depth, degenerate box, bad view, ...).
        bad_views: image path -> reason, for views whose files could not be used.
    """

    pairs: list[ScoredPair]
    candidates: int
    candidate_method: str
    scored: int
    in_range: int
    skips: SkipCounter
    bad_views: dict[str, str] = field(default_factory=dict)


def _degenerate(o: Overlap, min_box: float) -> bool:
    return o.box0 is None or o.box1 is None or bool((box_size(np.stack([o.box0, o.box1])) < min_box).any())


@dataclass
class PairPlan:
    """The candidate pairs of a scene that get scored, in scoring order, and how they were found.

    Attributes:
        pairs: ``(P, 2)`` view indices ``i < j``; covisible: ``(P,)`` sparse points each shares.
        candidates, candidate_method: candidate pairs found, and how (before dropping and pre-sampling).
        dense: whether the pairs are scored from depth maps (else from sparse points).
        skips: candidates dropped so far, by reason.
    """

    pairs: np.ndarray
    covisible: np.ndarray
    candidates: int
    candidate_method: str
    dense: bool
    skips: SkipCounter

    def __len__(self) -> int:
        return len(self.pairs)

    def chunks(self, size: int) -> list[tuple[int, int]]:
        """``[start, stop)`` slices of at most ``size`` pairs, in order, as few as can be and of sizes that differ
        by one at most (so that the tasks scoring them end together); none when one task scores them all."""
        n = len(self)
        if n <= size:
            return []
        k = -(-n // size)
        return [(n * c // k, n * (c + 1) // k) for c in range(k)]


@dataclass
class ScoredChunk:
    """The scored pairs of ``plan.pairs[start:stop]``: those with an overlap, and the skips and bad
    views (image path -> reason) of the others. Chunks of one plan can be scored anywhere."""

    start: int
    stop: int
    scored: list[ScoredPair]
    skips: SkipCounter
    bad_views: dict[str, str]


def plan_pairs(scene: Scene, config: BuildSettings) -> PairPlan:
    """The candidates of ``scene`` to score: covisible pairs, with depth on both sides for dense ground
    truth, pre-sampled by their proxy overlap when there are far more than ``pairs_per_scene`` needs.

    Raises ``BadInputError`` when the scene has nothing to compute overlaps from.
    """
    skips = SkipCounter()
    candidates = candidate_pairs(scene, config.min_covisible, skips)
    dense = scene.has_dense_depth
    pairs, covisible, proxy = candidates.pairs, candidates.covisible, candidates.proxy
    if dense:
        with_depth = np.array([v.has_depth for v in scene.views])
        usable = with_depth[pairs[:, 0]] & with_depth[pairs[:, 1]] if len(pairs) else np.zeros(0, bool)
        skips.add("no-depth", int((~usable).sum()))
        pairs, covisible, proxy = pairs[usable], covisible[usable], proxy[usable]

    limit = config.pairs_per_scene
    if limit and len(pairs) > config.candidates_per_pair * limit:
        chosen = balanced_sample(
            proxy,
            math.ceil(config.candidates_per_pair * limit),
            np.linspace(0, 1, PRESAMPLE_BINS + 1),
            scene_rng(config.seed, scene.id, "presample"),
        )
        pairs, covisible = pairs[chosen], covisible[chosen]
    return PairPlan(pairs, covisible, len(candidates), candidates.method, dense, skips)


def score_chunk(
    scene: Scene, plan: PairPlan, scorer: PairScorer, start: int, stop: int, progress: Progress
) -> ScoredChunk:
    """Score ``plan.pairs[start:stop]`` (dense overlaps by ``scorer``, or from sparse points)."""
    skips = SkipCounter()
    scored: list[ScoredPair] = []
    pairs, covisible = plan.pairs[start:stop].tolist(), plan.covisible[start:stop].tolist()
    for n, ((i, j), shared) in enumerate(zip(pairs, covisible, strict=True)):
        if n % 16 == 0:
            progress("score", start + n, len(plan))
        try:
            overlap = scorer.score(i, j) if plan.dense else sparse_overlap(scene.views[i], scene.views[j])
        except BadInputError as e:
            skips.add(e.reason)
            continue
        scored.append(ScoredPair(i, j, shared, overlap))
    bad_views = {str(e.path): e.reason for e in scorer.bad_views.values()}
    return ScoredChunk(start, stop, scored, skips, bad_views)


def choose_pairs(scene_id: str, config: BuildSettings, plan: PairPlan, chunks: list[ScoredChunk]) -> Selection:
    """The pairs kept from the scored ``chunks``, which must cover ``plan`` in order: those in the
    overlap range with boxes that are not degenerate, balanced over the overlap bins."""
    starts, stops = [c.start for c in chunks], [c.stop for c in chunks]
    if starts != ([0, *stops[:-1]] if chunks else []) or (stops[-1] if chunks else 0) != len(plan):
        raise ValueError(f"scene {scene_id}: the scored chunks do not cover its {len(plan)} pairs in order")
    skips = SkipCounter()
    skips.update(plan.skips)
    bad_views: dict[str, str] = {}
    for chunk in chunks:
        skips.update(chunk.skips)
        bad_views.update(chunk.bad_views)
    scored = [s for chunk in chunks for s in chunk.scored]
    in_range = [s for s in scored if config.min_overlap <= s.overlap.overlap <= config.max_overlap]
    usable_pairs = [s for s in in_range if not _degenerate(s.overlap, config.min_box)]
    skips.add("degenerate-box", len(in_range) - len(usable_pairs))
    keep = balanced_sample(
        np.array([s.overlap.overlap for s in usable_pairs]),
        config.pairs_per_scene or len(usable_pairs),
        overlap_edges(config.min_overlap, config.max_overlap, config.overlap_bins),
        scene_rng(config.seed, scene_id, "sample"),
    )
    return Selection(
        pairs=[usable_pairs[k] for k in keep],
        candidates=plan.candidates,
        candidate_method=plan.candidate_method,
        scored=len(scored),
        in_range=len(in_range),
        skips=skips,
        bad_views=bad_views,
    )


def select_pairs(scene: Scene, config: BuildSettings, scorer: PairScorer, progress: Progress) -> Selection:
    """Choose the scene's pairs in this process: :func:`plan_pairs`, one :func:`score_chunk` of all of
    them, :func:`choose_pairs`. Raises ``BadInputError`` when the scene has nothing to compute overlaps from.
    """
    plan = plan_pairs(scene, config)
    return choose_pairs(scene.id, config, plan, [score_chunk(scene, plan, scorer, 0, len(plan), progress)])
