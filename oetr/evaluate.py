"""What overlap guidance buys: match every pair with and without boxes and measure the poses.

Overlap modes, run side by side over the same pairs (a pair that cannot run in one mode is skipped
in all of them):

* ``none``: plain matching of the whole images;
* ``gt``: matching guided by the ground-truth boxes (the upper bound of guidance);
* ``model``: matching guided by the boxes an OETR checkpoint predicts;
* ``matches``: matching guided by the boxes of a cheap first matching pass (the baseline users try
  first, :mod:`oetr.matches_overlap`).

Each pair is matched with :func:`oetr.guided.match_pair` (plain matching resizes each image to
``long_side``; guided matching crops and rescales, falling back to plain matching for degenerate
boxes or too few matches) and measured with :func:`oetr.metrics.evaluate_pair` against the true
pose. The RANSAC threshold is given in pixels at the plain matching resolution, the field's protocol
(e.g. 1 px at 640 px), and converted for the original-pixel keypoints by the plain resize ratios
(:func:`original_pixel_threshold`), the same for every mode: modes then differ in their matches only.
A pair's scale ratio (for the strata of the paper's Table 2) is Eq. 5 of its ground-truth boxes,
unknown without them.

:func:`run_evaluation` writes into its output folder: ``report.json`` (every metric of
:mod:`oetr.metrics`, overall and per stratum, per mode; the skipped pairs), ``pairs.jsonl`` (one line
per pair and mode: the :class:`~oetr.metrics.PairResult` plus the boxes used, what the matcher saw
and the time), ``report.md``, ``pose_error.png`` and ``matches/<key>_<mode>.png`` for the first pairs.
"""

from __future__ import annotations

import itertools
import json
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path

# cv2 before anything that may import pycolmap (see oetr.cli).
import cv2
import numpy as np
from tqdm import tqdm

from oetr import __version__
from oetr.boxes import scale_stratum
from oetr.eval_inputs import Pair, PairInput, Skipped
from oetr.eval_report import (
    GT_BOX_BGR,
    GUIDE_BOX_BGR,
    UNKNOWN_STRATUM,
    draw_matches,
    markdown_report,
    match_caption,
    mode_summary,
    plot_pose_errors,
    skipped_summary,
)
from oetr.guided import PairMatches, Window, match_pair
from oetr.matchers import Matcher
from oetr.matches_overlap import MatchesOverlap
from oetr.metrics import EPIPOLAR_THRESHOLD, RANSAC_THRESHOLD, PairResult, epipolar_errors, evaluate_pair

NONE, GT, MODEL, MATCHES = "none", "gt", "model", "matches"
OVERLAP_MODES = (NONE, GT, MODEL, MATCHES)
RANSAC_METHODS = {"ransac": cv2.RANSAC, "magsac": cv2.USAC_MAGSAC}
MODEL_INPUT = "model-input"  # skip reason: the network cannot take one of the images


class ModelInputError(ValueError):
    """The model cannot take a pair's images (e.g. one is smaller than the network stride)."""


@dataclass(frozen=True)
class EvaluationSettings:
    """How every pair is matched and measured.

    Attributes:
        long_side: plain matching resizes each image to this long side (``None``: native size).
        ransac: ``"ransac"`` (the field's protocol) or ``"magsac"`` (OpenCV's USAC MAGSAC++).
        ransac_threshold: RANSAC inlier threshold in pixels at the plain matching resolution.
        min_matches, min_box_side: guided matching's fallback rules (see :func:`oetr.guided.match_pair`).
        box_margin: estimated boxes (``model``, ``matches``) are widened by this fraction of their size
            on every side before guiding (:func:`oetr.guided.widen_box`); ground-truth boxes are not.
        model_threads: torch threads of the model's predictions (``None``: torch's setting). One by
            default: between matching calls, with the cores busy, more threads wait for each other
            (``bench/guided.py`` measures it).
    """

    long_side: int | None = 640
    ransac: str = "ransac"
    ransac_threshold: float = RANSAC_THRESHOLD
    min_matches: int = 20
    min_box_side: float = 8.0
    box_margin: float = 0.1
    model_threads: int | None = 1

    def __post_init__(self):
        if self.ransac not in RANSAC_METHODS:
            raise ValueError(f"unknown RANSAC method {self.ransac!r}; choose one of {', '.join(RANSAC_METHODS)}")
        if not self.ransac_threshold > 0:
            raise ValueError(f"the RANSAC threshold must be positive, got {self.ransac_threshold}")
        if self.long_side is not None and self.long_side < 8:
            raise ValueError(f"the long side must be at least 8 px, got {self.long_side}")
        if not 0 <= self.box_margin <= 1:
            raise ValueError(f"the box margin must lie in [0, 1], got {self.box_margin}")
        if self.model_threads is not None and self.model_threads < 1:
            raise ValueError(f"the model needs at least one thread, got {self.model_threads}")


@dataclass
class ModeOutcome:
    """One pair matched in one overlap mode.

    Attributes:
        box0, box1: the boxes that guided matching (xyxy, image pixels), ``None`` for ``none``.
        matched: keypoints and matches (original pixels), the matching path and windows.
        result: the pair's metrics; seconds: wall time of boxes (model prediction) plus matching.
    """

    mode: str
    box0: np.ndarray | None
    box1: np.ndarray | None
    matched: PairMatches
    result: PairResult
    seconds: float


@dataclass
class PairOutcome:
    """A pair and its outcome in every mode (in the order the modes were asked for)."""

    pair: Pair
    modes: dict[str, ModeOutcome]


def original_pixel_threshold(
    threshold: float, K0: np.ndarray, K1: np.ndarray, scale0: Sequence[float], scale1: Sequence[float]
) -> float:
    """A RANSAC threshold in pixels at the matching resolution -> pixels of the original images.

    :func:`oetr.metrics.evaluate_pair` divides its threshold by the mean focal length of ``K0``,
    ``K1`` (original pixels); RANSAC on the resized images would divide ``threshold`` by the mean
    focal length of the resized cameras, ``mean(sx0 fx0, sy0 fy0, sx1 fx1, sy1 fy1)``. The returned
    threshold makes the two equal: ``threshold / s`` when both images are resized by ``s``.

    Args:
        K0, K1: ``(3, 3)`` intrinsics of the original images.
        scale0, scale1: ``(sx, sy)`` resized / original pixels of each image (:attr:`oetr.guided.Window.scale`).
    """
    focal = np.mean([K0[0, 0], K0[1, 1], K1[0, 0], K1[1, 1]])
    resized = np.mean([scale0[0] * K0[0, 0], scale0[1] * K0[1, 1], scale1[0] * K1[0, 0], scale1[1] * K1[1, 1]])
    return float(threshold * focal / resized)


def overlap_boxes(
    mode: str, pair: Pair, model=None, first_pass: MatchesOverlap | None = None, model_threads: int | None = None
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The boxes that guide matching in ``mode``: none, the ground truth, the model's prediction, or
    the first matching pass's (``first_pass``).

    Raises:
        ValueError: ``gt`` for a pair without boxes, ``model`` without a model, ``matches`` without a
            first pass, an unknown mode;
            ModelInputError: an image the model cannot take.
    """
    if mode == NONE:
        return None, None
    if mode == GT:
        if pair.box0 is None or pair.box1 is None:
            raise ValueError(f"pair {pair.key}: no ground-truth boxes for --overlap gt")
        return pair.box0, pair.box1
    if mode == MODEL:
        if model is None:
            raise ValueError("--overlap model needs a model (a checkpoint)")
        try:
            boxes = model.predict(pair.image0, pair.image1, color="rgb", threads=model_threads)
        except (TypeError, ValueError) as e:
            raise ModelInputError(f"pair {pair.key}: {e}") from e
        return boxes["box0"], boxes["box1"]
    if mode == MATCHES:
        if first_pass is None:
            raise ValueError("--overlap matches needs a first-pass estimator (MatchesOverlap)")
        return first_pass(pair.image0, pair.image1)
    raise ValueError(f"unknown overlap mode {mode!r}; choose from {', '.join(OVERLAP_MODES)}")


def evaluate_pair_modes(
    pair: Pair,
    matcher: Matcher,
    modes: Sequence[str],
    settings: EvaluationSettings,
    model=None,
    first_pass: MatchesOverlap | None = None,
) -> PairOutcome:
    """Match and measure one pair in every mode (see the module docstring)."""
    plain0 = Window.whole(pair.image0.shape[1], pair.image0.shape[0], settings.long_side)
    plain1 = Window.whole(pair.image1.shape[1], pair.image1.shape[0], settings.long_side)
    threshold = original_pixel_threshold(settings.ransac_threshold, pair.K0, pair.K1, plain0.scale, plain1.scale)
    ratio = pair.scale_ratio
    outcomes = {}
    for mode in modes:
        start = time.perf_counter()
        box0, box1 = overlap_boxes(mode, pair, model, first_pass, settings.model_threads)
        matched = match_pair(
            matcher,
            pair.image0,
            pair.image1,
            box0,
            box1,
            long_side=settings.long_side,
            min_matches=settings.min_matches,
            min_box_side=settings.min_box_side,
            box_margin=0.0 if mode == GT else settings.box_margin,
        )
        seconds = time.perf_counter() - start
        m = matched.matches
        result = evaluate_pair(
            m.mkpts0,
            m.mkpts1,
            pair.K0,
            pair.K1,
            pair.T_0to1,
            len(m.kpts0),
            len(m.kpts1),
            key=pair.key,
            scale_ratio=ratio,
            path=matched.path,
            ransac_threshold=threshold,
            ransac_method=RANSAC_METHODS[settings.ransac],
        )
        outcomes[mode] = ModeOutcome(mode, box0, box1, matched, result, seconds)
    return PairOutcome(pair, outcomes)


def evaluate_pairs(
    pairs: Iterable[Pair | Skipped],
    matcher: Matcher,
    modes: Sequence[str],
    settings: EvaluationSettings,
    model=None,
    first_pass: MatchesOverlap | None = None,
) -> Iterator[PairOutcome | Skipped]:
    """:func:`evaluate_pair_modes` over a stream of pairs; skips pass through, and a pair whose images
    the model cannot take becomes one (:data:`MODEL_INPUT`)."""
    for pair in pairs:
        if isinstance(pair, Skipped):
            yield pair
            continue
        try:
            yield evaluate_pair_modes(pair, matcher, modes, settings, model, first_pass)
        except ModelInputError as e:
            yield Skipped(pair.key, MODEL_INPUT, str(e))


def _box(box: np.ndarray | None) -> list[float] | None:
    return None if box is None else [round(float(v), 2) for v in box]


def pair_record(pair: Pair, outcome: ModeOutcome) -> dict:
    """One line of ``pairs.jsonl``: the mode, the image names, the :class:`PairResult` fields (errors in
    degrees, ``Infinity`` on failure), the stratum, the boxes used, the windows the matcher saw
    (``[x0, y0, width, height, out_width, out_height]`` each) and the seconds."""
    result = outcome.result
    stratum = UNKNOWN_STRATUM if result.scale_ratio is None else scale_stratum(result.scale_ratio)
    windows = [[w.x0, w.y0, w.width, w.height, w.out_width, w.out_height] for w in outcome.matched.windows]
    return {
        "mode": outcome.mode,
        "image0": pair.name0,
        "image1": pair.name1,
        **result.to_dict(),
        "stratum": stratum,
        "box0": _box(outcome.box0),
        "box1": _box(outcome.box1),
        "windows": windows,
        "seconds": round(outcome.seconds, 4),
    }


def _first_pass_settings(first_pass: MatchesOverlap) -> dict:
    return {f.name: getattr(first_pass, f.name) for f in fields(first_pass) if f.init}


def match_picture(pair: Pair, outcome: ModeOutcome) -> np.ndarray:
    """The match picture of one mode: correct matches (epipolar test of :mod:`oetr.metrics`) in green,
    wrong ones in red, the guiding boxes thick and the ground-truth boxes thin; BGR."""
    m = outcome.matched.matches
    correct = epipolar_errors(m.mkpts0, m.mkpts1, pair.K0, pair.K1, pair.T_0to1) < EPIPOLAR_THRESHOLD
    boxes = [(pair.box0, pair.box1, GT_BOX_BGR, 1), (outcome.box0, outcome.box1, GUIDE_BOX_BGR, 2)]
    caption = match_caption(pair.key, outcome.mode, outcome.result)
    return draw_matches(pair.image0, pair.image1, m.mkpts0, m.mkpts1, correct, boxes, caption)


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
) -> dict:
    """Evaluate the first ``max_pairs`` pairs of an input (all by default) in every mode and write the
    outputs of the module docstring into ``out``; returns the report (``report.json``).

    Args:
        modes: overlap modes (:data:`OVERLAP_MODES`), in the order of the report's rows.
        model: an :class:`oetr.model.OETR` for the ``model`` mode.
        first_pass: the estimator of the ``matches`` mode (default: :class:`MatchesOverlap`'s defaults).
        match_pictures: pairs to draw (the first ones), every mode each.
        info: extra settings to record in the report (e.g. the matcher's name and options).
    Raises:
        ValueError: an unknown or repeated mode, ``gt`` for an input without boxes, ``model`` without a model.
    """
    settings = settings or EvaluationSettings()
    modes = list(modes)
    unknown = [m for m in modes if m not in OVERLAP_MODES]
    if unknown or not modes or len(set(modes)) != len(modes):
        raise ValueError(f"overlap modes must be distinct ones of {', '.join(OVERLAP_MODES)}, got {modes}")
    if GT in modes and not pair_input.has_boxes:
        raise ValueError(
            f"--overlap gt needs ground-truth boxes, which the pairs of {pair_input.description} do not have "
            "(shards and OETR-assets pairs files have them, SuperGlue pairs files do not)"
        )
    if MODEL in modes and model is None:
        raise ValueError("--overlap model needs a model (a checkpoint)")
    out = Path(out)
    pictures = out / "matches"
    pictures.mkdir(parents=True, exist_ok=True)
    for stale in pictures.glob("*.png"):  # from an earlier run into the same folder
        stale.unlink()

    pairs = itertools.islice(pair_input.pairs, max_pairs)
    total = pair_input.total if max_pairs is None else min(max_pairs, pair_input.total or max_pairs)
    results: dict[str, list[PairResult]] = {mode: [] for mode in modes}
    seconds: dict[str, list[float]] = {mode: [] for mode in modes}
    skipped: list[Skipped] = []
    first_pass = first_pass or MatchesOverlap()
    outcomes = evaluate_pairs(pairs, matcher, modes, settings, model, first_pass)
    bar = tqdm(outcomes, total=total, unit="pair", disable=not progress)
    with open(out / "pairs.jsonl", "w") as lines:
        for item in bar:
            if isinstance(item, Skipped):
                skipped.append(item)
                bar.set_postfix(skipped=len(skipped))
                continue
            drawn = len(results[modes[0]]) < match_pictures
            for mode, outcome in item.modes.items():
                results[mode].append(outcome.result)
                seconds[mode].append(outcome.seconds)
                lines.write(json.dumps(pair_record(item.pair, outcome)) + "\n")
                if drawn:
                    cv2.imwrite(str(pictures / f"{item.pair.key}_{mode}.png"), match_picture(item.pair, outcome))
    bar.close()

    report = {
        "oetr_version": __version__,
        "input": pair_input.description,
        "settings": {
            **(info or {}),
            **asdict(settings),
            **({"matches": _first_pass_settings(first_pass)} if MATCHES in modes else {}),
        },
        "overlap_modes": modes,
        "pairs": len(results[modes[0]]),
        "skipped": skipped_summary(skipped),
        "modes": {mode: mode_summary(results[mode], seconds[mode]) for mode in modes},
    }
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    (out / "report.md").write_text(markdown_report(report))
    plot_pose_errors({mode: [r.error_pose for r in results[mode]] for mode in modes}, out / "pose_error.png")
    return report
