"""What overlap guidance buys: match every pair with and without boxes and measure the poses.

The overlap modes (:mod:`oetr.guidance.modes`) run side by side over the same pairs (a pair that
cannot run in one mode is skipped in all of them). Each pair is matched once per mode by
:func:`oetr.guidance.guide.guide_pair` (plain matching resizes each image to ``long_side``; guided matching
crops and rescales, falling back to plain matching for degenerate boxes or too few matches; the ``model`` mode
decides per pair between guided and plain matching, :attr:`EvaluationSettings.check`), the matches optionally
cached (:mod:`oetr.eval.cache`), and then measured with every pose estimator of
:attr:`EvaluationSettings.estimators` (:mod:`oetr.geometry.estimators`) at every threshold of the sweep.

Thresholds are given in pixels at the plain matching resolution, the field's protocol (e.g. 1 px at
640 px), and passed to the estimators in normalised units (:func:`oetr.geometry.estimators.normalized_threshold`),
the same for every mode: modes then differ in their matches only. The report's main metrics are those
of the first estimator at :attr:`EvaluationSettings.ransac_threshold`; its ``"poses"`` section gives
each estimator's AUC at the best threshold of the sweep, as glue-factory reports it. A pair's scale
ratio (for the strata of the paper's Table 2) is Eq. 5 of its ground-truth boxes, unknown without them.

:func:`run_evaluation` writes into its output folder: ``report.json`` (every metric of
:mod:`oetr.eval.metrics`, overall and per stratum, per mode; the sweep; the skipped pairs), ``pairs.jsonl``
(one line per pair and mode: the :class:`~oetr.eval.metrics.PairResult` plus the boxes used, what the
matcher saw, the time and every estimator's pose error), ``report.md``, ``pose_error.png`` and
``matches/<key>_<mode>.png`` for the first pairs. They are one commit (:mod:`oetr.utils.output_set`): a run
that fails or is stopped leaves an earlier run's outputs whole; the match cache (``OUT/cache`` by default) is not
one of them, it keeps what was matched.
"""

from __future__ import annotations

import itertools
import json
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import asdict
from pathlib import Path

import cv2
from tqdm import tqdm

from oetr import __version__
from oetr.data.record_checks import file_stem
from oetr.eval.cache import CachedMatches, MatchCache, entry_identity, matcher_settings, model_digest
from oetr.eval.inputs import Pair, PairInput, Skipped
from oetr.eval.metrics import PairResult, pair_result
from oetr.eval.pair_stream import ModeOutcome, PairOutcome, UndecodableError
from oetr.eval.pose_cache import pose_errors
from oetr.eval.report import (
    markdown_report,
    match_picture,
    mode_summary,
    pair_record,
    plot_pose_errors,
    skipped_summary,
    sweep_summary,
)
from oetr.eval.settings import EvaluationSettings
from oetr.geometry.estimators import make_estimator, normalized_threshold
from oetr.guidance.first_pass import MatchesOverlap
from oetr.guidance.guide import guide_pair
from oetr.guidance.matching import Window
from oetr.guidance.modes import (
    MATCHES,
    MODEL,
    MODEL_INPUT,
    NONE,
    ModelInputError,
    OverlapSources,
    check_modes,
    overlap_boxes,
)
from oetr.matchers import Matcher
from oetr.utils.files import write_text_atomically
from oetr.utils.output_set import OutputSet
from oetr.utils.signals import raise_if_interrupted

PAIRS_FILE, REPORT, REPORT_MD = "pairs.jsonl", "report.json", "report.md"
POSE_PLOT, PICTURES = "pose_error.png", "matches"


def _match_mode(
    pair: Pair,
    mode: str,
    matcher: Matcher,
    settings: EvaluationSettings,
    sources: OverlapSources,
    plain: CachedMatches | None = None,
) -> CachedMatches:
    """Boxes and matches of ``pair`` in ``mode``; a checked mode starts from ``plain`` (the ``none``
    mode's entry) when given, its seconds counted in."""
    start = time.perf_counter() - (plain.seconds if plain is not None else 0.0)
    matched, (box0, box1) = guide_pair(
        matcher,
        pair.image0,
        pair.image1,
        mode,
        lambda: overlap_boxes(mode, pair, sources, settings.model_threads),
        settings,
        plain=None if plain is None else plain.matched.matches,
    )
    return CachedMatches(box0, box1, matched, time.perf_counter() - start)


def evaluate_pair_modes(
    pair: Pair,
    matcher: Matcher,
    modes: Sequence[str],
    settings: EvaluationSettings,
    sources: OverlapSources | None = None,
    cache: MatchCache | None = None,
) -> PairOutcome:
    """Match (or load from ``cache``) and measure one pair in every mode (see the module docstring);
    ``sources`` has what the estimated modes need. The images are decoded only for a mode to match.

    Raises:
        UndecodableError: the images had to be decoded and do not decode (the pair is a skip).
    """
    sources = sources or OverlapSources()
    plain0, plain1 = (Window.whole(*size, settings.long_side) for size in pair.sizes)
    thresholds = {t: normalized_threshold(t, pair.geometry, plain0.scale, plain1.scale) for t in settings.thresholds}
    estimators = {name: make_estimator(name) for name in settings.estimators}
    images = pair.digest if cache is not None else None
    outcomes, plain_entry = {}, None  # the none mode's entry, where a checked mode starts from
    for mode in modes:
        entry, identity = None, None
        if cache is not None:
            identity = entry_identity(
                pair.key, images, mode, matcher_settings(matcher), settings.matching(mode), sources.identity(mode, pair)
            )
            entry = cache.load(identity, pair.sizes)
        cached = entry is not None
        if entry is None:
            plain = plain_entry if settings.check_of(mode) is not None else None
            entry = _match_mode(pair, mode, matcher, settings, sources, plain)
            if cache is not None:
                cache.store(identity, entry)
        if mode == NONE:
            plain_entry = entry
        m = entry.matched.matches
        poses = pose_errors(pair.key, pair.geometry, m, estimators, thresholds, cache and cache.poses)
        main = poses[settings.estimators[0]][settings.ransac_threshold]
        result = pair_result(
            m.mkpts0,
            m.mkpts1,
            pair.geometry,
            len(m.kpts0),
            len(m.kpts1),
            main,
            key=pair.key,
            scale_ratio=pair.scale_ratio,
            path=entry.matched.path,
        )
        outcomes[mode] = ModeOutcome(mode, entry.box0, entry.box1, entry.matched, result, poses, entry.seconds, cached)
    return PairOutcome(pair, outcomes)


def evaluate_pairs(
    pairs: Iterable[Pair | Skipped],
    matcher: Matcher,
    modes: Sequence[str],
    settings: EvaluationSettings,
    sources: OverlapSources | None = None,
    cache: MatchCache | None = None,
) -> Iterator[PairOutcome | Skipped]:
    """:func:`evaluate_pair_modes` over a stream of pairs; skips pass through, and a pair whose images
    do not decode or the model cannot take becomes one (its input's reason, :data:`oetr.guidance.modes.MODEL_INPUT`)."""
    for pair in pairs:
        if isinstance(pair, Skipped):
            yield pair
            continue
        try:
            yield evaluate_pair_modes(pair, matcher, modes, settings, sources, cache)
        except UndecodableError as e:
            yield e.skipped
        except ModelInputError as e:
            yield Skipped(pair.key, MODEL_INPUT, str(e))


def _drawable(outcome: PairOutcome) -> PairOutcome | Skipped:
    """``outcome`` with its images decoded, to be drawn (all its matches may come from the cache), or the
    pair's skip when they do not decode."""
    try:
        outcome.pair.images()
    except UndecodableError as e:
        return e.skipped
    return outcome


def run_evaluation(
    pair_input: PairInput,
    matcher: Matcher,
    modes: Sequence[str],
    out: str | Path,
    settings: EvaluationSettings | None = None,
    *,
    model=None,
    max_pairs: int | None = None,
    match_pictures: int = 3,
    progress: bool = True,
    info: dict | None = None,
    first_pass: MatchesOverlap | None = None,
    cache: MatchCache | None = None,
) -> dict:
    """Evaluate the first ``max_pairs`` pairs of an input (all by default) in every mode and write the
    outputs of the module docstring into ``out``; returns the report (``report.json``).

    Args:
        modes: overlap modes (:data:`oetr.guidance.modes.OVERLAP_MODES`), in the order of the report's rows.
        model: an :class:`oetr.model.OETR` for the ``model`` mode.
        first_pass: the estimator of the ``matches`` mode (default: :class:`MatchesOverlap`'s defaults).
        match_pictures: pairs to draw (the first ones), every mode each.
        info: extra settings to record in the report (e.g. the matcher's name and options).
        cache: where matches are looked up and stored (``None``: match everything, store nothing); the
            matcher must then record its settings (:func:`matcher_settings`).
    Raises:
        ValueError: an unknown or repeated mode, ``gt`` for an input without boxes, ``model`` without a model.
    """
    settings = settings or EvaluationSettings()
    modes = check_modes(modes, pair_input, model)
    first_pass = first_pass or MatchesOverlap()
    digest = model_digest(model) if cache is not None and MODEL in modes else None
    if cache is not None:
        matcher_settings(matcher)  # fail before any work
    sources = OverlapSources(model if MODEL in modes else None, first_pass, digest)
    pairs = itertools.islice(pair_input.pairs, max_pairs)
    total = pair_input.total if max_pairs is None else min(max_pairs, pair_input.total or max_pairs)
    tally = _Tally(modes, settings)
    with OutputSet(out) as outputs:  # the outputs below replace an earlier run's together, or not at all
        outcomes = evaluate_pairs(pairs, matcher, modes, settings, sources, cache)
        with tqdm(outcomes, total=total, unit="pair", disable=not progress) as bar:
            _write_outcomes(bar, tally, outputs, match_pictures)
        report = {
            "oetr_version": __version__,
            "input": pair_input.description,
            "settings": {
                **(info or {}),
                **asdict(settings),
                **({"matches": first_pass.settings()} if MATCHES in modes else {}),
            },
            **tally.summary(),
        }
        if cache is not None:
            report["cache"] = {"folder": str(cache.folder), **cache.counts(), "poses": cache.poses.counts()}
        outputs.write(REPORT, lambda path: write_text_atomically(path, json.dumps(report, indent=2) + "\n"))
        outputs.write(REPORT_MD, lambda path: write_text_atomically(path, markdown_report(report)))
        errors = {mode: [r.error_pose for r in tally.results[mode]] for mode in modes}
        outputs.write(POSE_PLOT, lambda path: plot_pose_errors(errors, path))
        outputs.commit([PAIRS_FILE, REPORT, REPORT_MD, POSE_PLOT, PICTURES])
    return report


class _Tally:
    """What the report sums over the evaluated pairs: per mode their results, seconds and pose errors per
    estimator and threshold; the skipped pairs."""

    def __init__(self, modes: list[str], settings: EvaluationSettings):
        self.modes = modes
        self.results: dict[str, list[PairResult]] = {mode: [] for mode in modes}
        self.seconds: dict[str, list[float]] = {mode: [] for mode in modes}
        self.errors = {m: {e: {t: [] for t in settings.thresholds} for e in settings.estimators} for m in modes}
        self.skipped: list[Skipped] = []

    @property
    def pairs(self) -> int:
        return len(self.results[self.modes[0]])

    def add(self, mode: str, outcome: ModeOutcome) -> None:
        self.results[mode].append(outcome.result)
        self.seconds[mode].append(outcome.seconds)
        for estimator, by_threshold in outcome.poses.items():
            for t, pose in by_threshold.items():
                self.errors[mode][estimator][t].append(pose.error_pose)

    def summary(self) -> dict:
        """The report's ``overlap_modes``, ``pairs``, ``skipped``, ``modes`` and ``poses``."""
        return {
            "overlap_modes": self.modes,
            "pairs": self.pairs,
            "skipped": skipped_summary(self.skipped),
            "modes": {mode: mode_summary(self.results[mode], self.seconds[mode]) for mode in self.modes},
            "poses": {mode: sweep_summary(self.errors[mode]) for mode in self.modes},
        }


def _write_outcomes(bar, tally: _Tally, outputs: OutputSet, match_pictures: int) -> None:
    """Every outcome of ``bar`` (a progress bar over :func:`evaluate_pairs`) into ``tally``, one line per mode
    into the staged ``pairs.jsonl`` and the first ``match_pictures`` pairs drawn into the staged ``matches/``."""
    pictures = outputs.staged(PICTURES)
    pictures.mkdir()
    with open(outputs.staged(PAIRS_FILE), "w") as lines:
        for item in bar:
            raise_if_interrupted()
            if not isinstance(item, Skipped) and tally.pairs < match_pictures:
                item = _drawable(item)
            if isinstance(item, Skipped):
                tally.skipped.append(item)
                bar.set_postfix(skipped=len(tally.skipped))
                continue
            drawn = tally.pairs < match_pictures
            for mode, outcome in item.modes.items():
                tally.add(mode, outcome)
                lines.write(json.dumps(pair_record(item.pair, outcome)) + "\n")
                if drawn:
                    picture = pictures / f"{file_stem(item.pair.key)}_{mode}.png"  # keys come from untrusted inputs
                    cv2.imwrite(str(picture), match_picture(item.pair, outcome))
