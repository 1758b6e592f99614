"""A report comparing reconstructions of the same images (e.g. matched with overlap guidance none / model /
matches): ``report.json`` and ``report.md`` (one table row per run)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from oetr.sfm.accuracy import POSITION_THRESHOLDS, ROTATION_THRESHOLDS, PoseAccuracy
from oetr.sfm.reconstruct import ReconstructionResult


@dataclass(frozen=True, eq=False)
class Run:
    """One reconstruction to report.

    Attributes:
        label: its name in the report (e.g. the overlap mode of the matching).
        result: what :func:`oetr.sfm.reconstruct` returned.
        accuracy: its pose accuracy (:func:`oetr.sfm.pose_accuracy`), ``None`` without ground truth.
        match_time: seconds the matching took (measured by the caller), ``None`` when not known.
    """

    label: str
    result: ReconstructionResult
    accuracy: PoseAccuracy | None = None
    match_time: float | None = None

    def to_dict(self) -> dict:
        return {
            "label": self.label,
            "match_time": self.match_time,
            "reconstruction": self.result.to_dict(),
            "accuracy": None if self.accuracy is None else self.accuracy.to_dict(),
        }


DEFINITIONS = {
    "mean_track_length": "observations per 3D point, mean over the points of the largest model",
    "mean_reprojection_error": "pixels, pycolmap's: mean over the 3D points of each point's mean reprojection error",
    "alignment": "least-squares similarity (Umeyama) of the camera centres of the images registered and in the "
    "ground truth, model to ground truth",
    "rotation_error": "degrees between the ground-truth and the aligned estimated world-to-camera rotation",
    "position_error": "distance of the aligned estimated camera centre to the ground-truth one, ground-truth units",
    "scene_extent": "median distance of the ground-truth camera centres to their centroid",
    "shares": "fraction of the ground-truth images within the threshold (rotation: degrees; position: fraction of "
    "the scene extent); unregistered images, and all images when the alignment is not determined, are failures",
    "timings": "wall-clock seconds; match time as measured by the caller",
}


def _number(value: float | None, digits: int) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def _percent(share: float | None) -> str:
    return "–" if share is None else f"{100 * share:.0f}"


def markdown_table(runs: Sequence[Run]) -> str:
    """The runs as a markdown table: registered images, 3D points, mean track length, mean reprojection error
    (px), match and mapping seconds, median rotation (degrees) and position (ground-truth units) errors, and
    the shares (%) within the rotation and position thresholds (those of the first run with an accuracy)."""
    first = next((run.accuracy for run in runs if run.accuracy is not None), None)
    rotation_thresholds = list(first.rotation_shares) if first else list(ROTATION_THRESHOLDS)
    position_thresholds = list(first.position_shares) if first else list(POSITION_THRESHOLDS)
    header = [
        "run",
        "registered",
        "points",
        "track length",
        "reproj. error px",
        "match s",
        "mapping s",
        "median rot. error °",
        "median pos. error",
        *[f"rot. ≤ {t:g}° %" for t in rotation_thresholds],
        *[f"pos. ≤ {100 * t:g}% extent %" for t in position_thresholds],
    ]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for run in runs:
        stats, acc = run.result.stats, run.accuracy
        row = [
            run.label,
            f"{stats.num_registered}/{stats.num_images}",
            str(stats.num_points3D),
            _number(stats.mean_track_length, 2),
            _number(stats.mean_reprojection_error, 3),
            _number(run.match_time, 2),
            _number(run.result.timings["mapping"], 2),
        ]
        if acc is None:
            row += ["–"] * (2 + len(rotation_thresholds) + len(position_thresholds))
        else:
            row += [_number(acc.median_rotation_error, 3), _number(acc.median_position_error, 4)]
            row += [_percent(acc.rotation_shares.get(t)) for t in rotation_thresholds]
            row += [_percent(acc.position_shares.get(t)) for t in position_thresholds]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def write_report(runs: Sequence[Run], out_dir: str | Path) -> tuple[Path, Path]:
    """Write ``out_dir/report.json`` (every run in full: statistics, timings, per-image errors, the
    alignment; with the definitions) and ``out_dir/report.md`` (:func:`markdown_table` and the definitions)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    json_path, md_path = out_dir / "report.json", out_dir / "report.md"
    report = {"runs": [run.to_dict() for run in runs], "definitions": DEFINITIONS}
    json_path.write_text(json.dumps(report, indent=2) + "\n")
    extent = next((r.accuracy.scene_extent for r in runs if r.accuracy is not None), None)
    notes = ["", "Definitions (report.json has them all):", ""]
    notes += [f"- {key}: {text}" for key, text in DEFINITIONS.items()]
    if extent is not None:
        notes.append(f"- scene extent of the ground truth: {extent:.4g}")
    md_path.write_text("# Reconstruction\n\n" + markdown_table(runs) + "\n".join(notes) + "\n")
    return json_path, md_path
