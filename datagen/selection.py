"""Which pairs of a scene a build keeps: candidates, pre-sampling, scoring, range and box checks, balanced sampling.

A function of the scene and the configuration alone (seeded by the configuration's seed and the
scene id), apart from writing anything: :func:`select_pairs` returns the chosen pairs with their
ground truth and the counts that describe how they were chosen.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from datagen.build_config import BuildConfig
from datagen.covisibility import candidate_pairs
from datagen.errors import BadInputError, SkipCounter
from datagen.overlap import Overlap, PairScorer, sparse_overlap
from datagen.sampling import balanced_sample, overlap_edges, scene_rng
from datagen.scene import Scene
from oetr.boxes import box_size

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


def select_pairs(scene: Scene, config: BuildConfig, scorer: PairScorer, progress: Progress) -> Selection:
    """Choose the scene's pairs (see the module docstring); ``scorer`` computes dense overlaps.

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

    scored: list[ScoredPair] = []
    for n, ((i, j), shared) in enumerate(zip(pairs.tolist(), covisible.tolist(), strict=True)):
        if n % 16 == 0:
            progress("score", n, len(pairs))
        try:
            overlap = scorer.score(i, j) if dense else sparse_overlap(scene.views[i], scene.views[j])
        except BadInputError as e:
            skips.add(e.reason)
            continue
        scored.append(ScoredPair(i, j, shared, overlap))

    in_range = [s for s in scored if config.min_overlap <= s.overlap.overlap <= config.max_overlap]
    usable_pairs = [s for s in in_range if not _degenerate(s.overlap, config.min_box)]
    skips.add("degenerate-box", len(in_range) - len(usable_pairs))
    keep = balanced_sample(
        np.array([s.overlap.overlap for s in usable_pairs]),
        limit or len(usable_pairs),
        overlap_edges(config.min_overlap, config.max_overlap, config.overlap_bins),
        scene_rng(config.seed, scene.id, "sample"),
    )
    return Selection(
        pairs=[usable_pairs[k] for k in keep],
        candidates=len(candidates),
        candidate_method=candidates.method,
        scored=len(scored),
        in_range=len(in_range),
        skips=skips,
        bad_views={str(e.path): e.reason for e in scorer.bad_views.values()},
    )
