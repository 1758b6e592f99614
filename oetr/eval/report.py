"""What ``oetr evaluate`` writes: the report (JSON and markdown), the per-pair lines, the pose-error
curves and match pictures.

The report holds, for each overlap mode, every metric of :mod:`oetr.eval.metrics` over all pairs and per
scale-ratio stratum of the paper's Table 2, plus the stratum ``"unknown"`` for pairs without
ground-truth boxes (their scale ratio is not known), and the mean seconds per pair; and for each mode
and pose estimator the AUC at the best threshold of the sweep (:func:`sweep_summary`).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence

import cv2
import numpy as np

from oetr.eval.metrics import (
    AUC_THRESHOLDS,
    EPIPOLAR_THRESHOLD,
    PairResult,
    aggregate,
    epipolar_errors,
    pose_auc,
    summarize,
)
from oetr.eval.pair_stream import ModeOutcome, Pair
from oetr.geometry.boxes import scale_stratum
from oetr.utils.drawing import draw_box

UNKNOWN_STRATUM = "unknown"
PICTURE_HEIGHT = 480  # px, height of each image in a match picture
CAPTION_HEIGHT = 28  # px
CURVE_MAX_ERROR = 30.0  # degrees, the right end of the pose-error curves
# BGR colours of the match pictures.
CORRECT_BGR, WRONG_BGR = (0, 200, 0), (0, 0, 255)
GUIDE_BOX_BGR, GT_BOX_BGR = (0, 220, 255), (255, 255, 0)


def mode_summary(results: Sequence[PairResult], seconds: Sequence[float]) -> dict:
    """:func:`oetr.eval.metrics.aggregate` of one mode's pairs, with the ``"unknown"`` stratum (pairs without
    a scale ratio) and ``"seconds_per_pair"`` (mean of ``seconds``, boxes plus matching)."""
    summary = aggregate(results)
    summary["strata"][UNKNOWN_STRATUM] = summarize([r for r in results if r.scale_ratio is None])
    summary["seconds_per_pair"] = float(np.mean(seconds)) if len(seconds) else 0.0
    return summary


def sweep_summary(errors: dict[str, dict[float, Sequence[float]]]) -> dict:
    """Each estimator's pose AUC at the best threshold of the sweep, as glue-factory reports it: the
    threshold with the largest mean of AUC@5/10/20 (the smallest of equals).

    Args:
        errors: ``{estimator: {threshold px: pose errors of the pairs (degrees)}}``.
    Returns:
        ``{estimator: {"best_threshold", "auc@5", "auc@10", "auc@20", "thresholds": {"<px>": [AUC@5, @10, @20]}}}``.
    """
    summary = {}
    for estimator, by_threshold in errors.items():
        aucs = {t: pose_auc(e, AUC_THRESHOLDS) for t, e in sorted(by_threshold.items())}
        best = max(aucs, key=lambda t: np.mean(aucs[t]))  # max keeps the first of equals
        entry = {"best_threshold": best}
        entry.update({f"auc@{a:g}": v for a, v in zip(AUC_THRESHOLDS, aucs[best], strict=True)})
        entry["thresholds"] = {f"{t:g}": v for t, v in aucs.items()}
        summary[estimator] = entry
    return summary


def skipped_summary(skipped: Sequence) -> dict:
    """``{"count", "reasons": {reason: count}, "pairs": [{"key", "reason", "message"}]}`` of the skips."""
    return {
        "count": len(skipped),
        "reasons": dict(Counter(s.reason for s in skipped)),
        "pairs": [{"key": s.key, "reason": s.reason, "message": s.message} for s in skipped],
    }


def _pairs(count: int) -> str:
    return f"{count} pair" if count == 1 else f"{count} pairs"


def _percent(value: float) -> str:
    return f"{100 * value:.1f}"


def _settings_line(settings: dict) -> str:
    long_side = settings.get("long_side") or "native"
    parts = [f"matcher {settings.get('matcher', '?')}", f"long side {long_side}"]
    estimator = (settings.get("estimators") or ["ransac"])[0]
    parts.append(f"pose by {estimator} at {settings.get('ransac_threshold', '?')} px")
    if settings.get("checkpoint"):
        parts.append(f"checkpoint {settings['checkpoint']}")
    return ", ".join(parts)


def markdown_report(report: dict) -> str:
    """The report as markdown: a header, a table with one row per overlap mode (AUC@5/10/20, mAA@10,
    precision P, matching score MS in percent; mean matches; pairs matched guided; seconds per pair),
    AUC@10 per scale-ratio stratum (the paper's Table 2); with several estimators or thresholds, each
    estimator's AUC at its best threshold of the sweep."""
    modes, skipped = report["modes"], report["skipped"]
    reasons = ", ".join(f"{n} {reason}" for reason, n in skipped["reasons"].items())
    skipped_text = f"{skipped['count']} skipped" + (f" ({reasons})" if reasons else "")
    lines = [
        "# oetr evaluate",
        "",
        f"Input: {report['input']}",
        "",
        f"{_pairs(report['pairs'])} evaluated, {skipped_text}; {_settings_line(report['settings'])}.",
        "",
    ]
    lines += [
        "| overlap | pairs | AUC@5 | AUC@10 | AUC@20 | mAA@10 | P | MS | matches | guided | s/pair |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for mode, s in modes.items():
        guided = "-" if mode == "none" else f"{s['paths'].get('guided', 0)}/{s['pairs']}"
        cells = [mode, str(s["pairs"])]
        cells += [_percent(s[k]) for k in ("auc@5", "auc@10", "auc@20", "maa@10", "precision", "matching_score")]
        cells += [f"{s['num_matches']:.0f}", guided, f"{s['seconds_per_pair']:.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "AUC@5/10/20: pose AUC (%); mAA@10: IMC mean average accuracy (%); P: precision, MS: matching score (%);",
        "matches: mean per pair; guided: pairs matched in their boxes (the others fell back to whole images).",
    ]
    for mode, s in modes.items():
        if set(s["paths"]) - {"plain"}:
            paths = ", ".join(f"{path} {n}" for path, n in sorted(s["paths"].items(), key=lambda item: -item[1]))
            lines.append(f"Paths of {mode}: {paths}.")
    if modes:
        counts = next(iter(modes.values()))["strata"]  # the same pairs in every mode
        strata = [name for name, c in counts.items() if name != UNKNOWN_STRATUM or c["pairs"]]
        lines += [
            "",
            "AUC@10 (%) per overlap scale ratio (ground-truth boxes, paper Eq. 5), as in the paper's Table 2:",
        ]
        lines += ["", "| overlap | " + " | ".join(f"{n} ({_pairs(counts[n]['pairs'])})" for n in strata) + " |"]
        lines.append("|---|" + "---:|" * len(strata))
        for mode, s in modes.items():
            cells = [_percent(s["strata"][n]["auc@10"]) if s["strata"][n]["pairs"] else "-" for n in strata]
            lines.append(f"| {mode} | " + " | ".join(cells) + " |")
    poses = report.get("poses") or {}
    combinations = sum(len(s["thresholds"]) for s in next(iter(poses.values()), {}).values())
    if combinations > 1:  # more than the main table's estimator and threshold
        lines += [
            "",
            "Pose AUC@5/10/20 (%) per estimator at the best threshold of the sweep (px at the plain resolution):",
        ]
        lines += [
            "",
            "| overlap | estimator | AUC@5 | AUC@10 | AUC@20 | best px | thresholds |",
            "|---|---|---:|---:|---:|---:|---|",
        ]
        for mode, by_estimator in poses.items():
            for estimator, s in by_estimator.items():
                cells = [mode, estimator, *(_percent(s[f"auc@{a:g}"]) for a in AUC_THRESHOLDS)]
                cells += [f"{s['best_threshold']:g}", ", ".join(s["thresholds"])]
                lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_pose_errors(errors_by_mode: dict[str, Sequence[float]], path, max_error: float = CURVE_MAX_ERROR) -> None:
    """Cumulative pose-error curves, one line per mode: the share of pairs with error <= x degrees
    (failures never count), for x in ``[0, max_error]``; written as an image to ``path``."""
    from matplotlib.figure import Figure

    x = np.linspace(0.0, max_error, 601)
    figure = Figure(figsize=(6, 4.2), layout="constrained")
    axes = figure.subplots()
    for mode, errors in errors_by_mode.items():
        errors = np.asarray(errors, np.float64)
        share = (errors[None, :] <= x[:, None]).mean(1) if errors.size else np.zeros_like(x)
        auc10 = pose_auc(errors, (10.0,))[0]
        axes.plot(x, share, label=f"{mode} (AUC@10 {100 * auc10:.1f}%, {errors.size} pairs)")
    for threshold in (5, 10, 20):
        axes.axvline(threshold, color="0.8", linewidth=0.8, zorder=0)
    axes.set(xlim=(0, max_error), ylim=(0, 1), xlabel="pose error (degrees)", ylabel="share of pairs")
    axes.set_title("Cumulative pose error: max(rotation, translation angle)")
    axes.legend(loc="lower right")
    axes.grid(alpha=0.3)
    figure.savefig(path, dpi=110)


def _fixed(xy: np.ndarray, shift: int = 4) -> np.ndarray:
    """COLMAP pixel coordinates -> OpenCV drawing points (integer pixel centres) in 1/16 pixels."""
    return np.round((np.asarray(xy, np.float64) - 0.5) * (1 << shift)).astype(np.int32)


def draw_matches(
    image0: np.ndarray,
    image1: np.ndarray,
    mkpts0: np.ndarray,
    mkpts1: np.ndarray,
    correct: np.ndarray,
    boxes: Sequence[tuple[np.ndarray | None, np.ndarray | None, tuple[int, int, int], int]] = (),
    caption: str = "",
    height: int = PICTURE_HEIGHT,
) -> np.ndarray:
    """A picture of matches: both RGB images side by side at ``height`` px, correct matches in green
    and wrong ones in red, ``boxes`` drawn as ``(box0, box1, bgr colour, thickness)``, ``caption`` above.

    Args:
        image0, image1: ``(H_i, W_i, 3)`` uint8 RGB; mkpts0, mkpts1: ``(K, 2)`` matched pixels in them.
        correct: ``(K,)`` bool.
    Returns:
        ``(CAPTION_HEIGHT + height, W, 3)`` uint8 BGR (for ``cv2.imwrite``).
    """
    scales = [height / image0.shape[0], height / image1.shape[0]]
    panels = [
        cv2.resize(image[..., ::-1], (max(1, round(image.shape[1] * s)), height), interpolation=cv2.INTER_AREA)
        for image, s in ((image0, scales[0]), (image1, scales[1]))
    ]
    gap = 8
    offset = np.array([panels[0].shape[1] + gap, 0.0])
    canvas = np.full((height, panels[0].shape[1] + gap + panels[1].shape[1], 3), 255, np.uint8)
    canvas[:, : panels[0].shape[1]] = panels[0]
    canvas[:, int(offset[0]) :] = panels[1]
    p0, p1 = _fixed(np.asarray(mkpts0) * scales[0]), _fixed(np.asarray(mkpts1) * scales[1] + offset)
    correct = np.asarray(correct, bool)
    for keep, colour in ((~correct, WRONG_BGR), (correct, CORRECT_BGR)):
        for a, b in zip(p0[keep], p1[keep], strict=True):
            cv2.line(canvas, tuple(a), tuple(b), colour, 1, cv2.LINE_AA, shift=4)
            cv2.circle(canvas, tuple(a), 2 << 4, colour, -1, cv2.LINE_AA, shift=4)
            cv2.circle(canvas, tuple(b), 2 << 4, colour, -1, cv2.LINE_AA, shift=4)
    for box0, box1, colour, thickness in boxes:
        for box, s, dx in ((box0, scales[0], 0), (box1, scales[1], int(offset[0]))):
            if box is not None:
                draw_box(canvas, box, colour, s, (dx, 0), thickness)
    band = np.zeros((CAPTION_HEIGHT, canvas.shape[1], 3), np.uint8)
    cv2.putText(band, caption, (6, CAPTION_HEIGHT - 9), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return np.concatenate([band, canvas], axis=0)


def match_caption(key: str, mode: str, result: PairResult) -> str:
    """``"<key> | <mode>: c/m correct, pose error e deg (path)"``."""
    error = f"{result.error_pose:.1f} deg" if math.isfinite(result.error_pose) else "failed"
    return f"{key} | {mode}: {result.num_correct}/{result.num_matches} correct, pose error {error} ({result.path})"


def _box(box: np.ndarray | None) -> list[float] | None:
    return None if box is None else [round(float(v), 2) for v in box]


def pair_record(pair: Pair, outcome: ModeOutcome) -> dict:
    """One line of ``pairs.jsonl``: the mode, the image names, the :class:`PairResult` fields (errors in
    degrees, ``Infinity`` on failure), the stratum, the boxes used, the windows the matcher saw
    (``[x0, y0, width, height, out_width, out_height]`` each), why that matching path was taken and what a
    guidance check verified in the results it compared (:mod:`oetr.guidance.check`), the seconds, whether
    the matches came from the cache, and ``pose_errors``: ``{estimator: {"<threshold px>": pose error}}``."""
    result = outcome.result
    stratum = UNKNOWN_STRATUM if result.scale_ratio is None else scale_stratum(result.scale_ratio)
    windows = [[w.x0, w.y0, w.width, w.height, w.out_width, w.out_height] for w in outcome.matched.windows]
    poses = {e: {f"{t:g}": p.error_pose for t, p in by_t.items()} for e, by_t in outcome.poses.items()}
    return {
        "mode": outcome.mode,
        "image0": pair.name0,
        "image1": pair.name1,
        **result.to_dict(),
        "stratum": stratum,
        "box0": _box(outcome.box0),
        "box1": _box(outcome.box1),
        "windows": windows,
        "reason": outcome.matched.reason,
        "verified": outcome.matched.verified,
        "seconds": round(outcome.seconds, 4),
        "cached": outcome.cached,
        "pose_errors": poses,
    }


def match_picture(pair: Pair, outcome: ModeOutcome) -> np.ndarray:
    """The match picture of one mode: correct matches (epipolar test of :mod:`oetr.eval.metrics`) in green,
    wrong ones in red, the guiding boxes thick and the ground-truth boxes thin; BGR."""
    m = outcome.matched.matches
    correct = epipolar_errors(m.mkpts0, m.mkpts1, pair.geometry) < EPIPOLAR_THRESHOLD
    boxes = [(pair.box0, pair.box1, GT_BOX_BGR, 1), (outcome.box0, outcome.box1, GUIDE_BOX_BGR, 2)]
    caption = match_caption(pair.key, outcome.mode, outcome.result)
    return draw_matches(pair.image0, pair.image1, m.mkpts0, m.mkpts1, correct, boxes, caption)
