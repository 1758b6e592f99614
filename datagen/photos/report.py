"""The per-scene report of ``datagen reconstruct``: ``report.json``, ``report.md`` and the table it prints."""

from __future__ import annotations

import json
from pathlib import Path

from datagen import __version__
from datagen.photos.config import SfMSettings
from datagen.photos.scene import STEPS, SceneResult
from oetr.utils.files import write_text_atomically

COLUMNS = ("scene", "images", "registered", "points", "track", "error px", "pts/image", "pairs", "verified", "seconds")


def _number(value, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def scene_row(r: SceneResult) -> list[str]:
    """One scene's cells, in :data:`COLUMNS` order."""
    return [
        r.scene,
        str(r.images),
        f"{r.registered} ({r.registered / r.images:.0%})" if r.images else "0",
        str(r.points),
        _number(r.track_length, 2),
        _number(r.reprojection_error, 2),
        _number(r.points_per_image, 0),
        str(r.pairs),
        str(r.verified_pairs),
        f"{sum(r.seconds.get(step, 0) for step in STEPS):.0f}",
    ]


def table(results: list[SceneResult], errors: dict[str, str]) -> str:
    """A Markdown table of every scene, with the gate's verdict and its reasons."""
    lines = [
        "| " + " | ".join((*COLUMNS, "gate")) + " |",
        "|" + "---|" * (len(COLUMNS) + 1),
    ]
    for r in results:
        verdict = "built" if r.passed else "failed: " + "; ".join(r.failures)
        lines.append("| " + " | ".join((*scene_row(r), verdict)) + " |")
    for scene, error in errors.items():
        lines.append("| " + " | ".join((scene, *["-"] * (len(COLUMNS) - 1), f"bad input: {error}")) + " |")
    return "\n".join(lines)


def write_report(out: Path, config: SfMSettings, results: list[SceneResult], errors: dict[str, str]) -> dict:
    """``out/report.json`` (settings, thresholds, per-scene results, totals) and ``out/report.md``; returns the
    report."""
    passed = [r for r in results if r.passed]
    report = {
        "version": __version__,
        "photos": str(config.photos),
        "settings": config.scene_settings(),
        "scenes": len(results) + len(errors),
        "passed": len(passed),
        "failed": {r.scene: r.failures for r in results if not r.passed},
        "bad_input": errors,
        "images": sum(r.images for r in results),
        "registered": sum(r.registered for r in results),
        "workspaces": str(out / "workspaces"),
        "results": [r.to_json() for r in results],
    }
    write_text_atomically(out / "report.json", json.dumps(report, indent=1) + "\n")
    gate = (
        f"registered share >= {config.min_registered:g}, mean reprojection error <= {config.max_reprojection_error:g}"
        f" px, mean track length >= {config.min_track_length:g}, points per registered image >= "
        f"{config.min_points_per_image:g}"
    )
    text = (
        f"# Reconstructed photo collections\n\n{len(passed)} of {report['scenes']} scenes built into "
        f"`{out / 'workspaces'}` (quality gate: {gate}).\n\n{table(results, errors)}\n"
    )
    write_text_atomically(out / "report.md", text)
    return report
