"""``datagen stats``: overlap and scale-ratio distributions of a build, printed and plotted."""

from __future__ import annotations

import itertools
from collections import Counter
from dataclasses import asdict
from pathlib import Path

import numpy as np

from datagen.errors import BadInputError, SkipCounter, logger
from oetr.boxes import SCALE_STRATUM_NAMES, scale_stratum
from oetr.records import PairRecord

OVERLAP_BINS = np.linspace(0.0, 1.0, 11)


def read_records(out: Path) -> list[dict]:
    """The valid records of ``out/pairs.jsonl`` (checked as shard records are); a bad line is logged and
    counted, and a file without one valid record is an error."""
    path = out / "pairs.jsonl"
    if not path.is_file():
        raise BadInputError(out, "no pairs.jsonl; run `datagen build` first", "no-pairs")
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise BadInputError(path, f"cannot read it ({e})", "unreadable") from e
    records, bad = [], SkipCounter()
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            records.append(asdict(PairRecord.from_json(line)))
        except ValueError as e:
            bad.skip(BadInputError(f"{path}:{number}", str(e), "bad-record"))
    if bad.total:
        logger.warning("%s: %d bad line(s) skipped (%s)", path, bad.total, bad.as_dict())
    if not records:
        raise BadInputError(path, f"no valid pair record ({bad.total} bad line(s))", "no-pairs")
    return records


def _bars(counts, labels, width: int = 40) -> list[str]:
    peak = max(max(counts), 1)
    return [f"  {label:>11}  {c:7d}  {'#' * round(width * c / peak)}" for label, c in zip(labels, counts, strict=True)]


def summarize(records: list[dict]) -> str:
    """Text histograms of overlap and scale-ratio strata, per split."""
    lines = []
    for split in sorted({r["split"] for r in records}):
        rs = [r for r in records if r["split"] == split]
        overlaps = np.array([r["overlap"] for r in rs])
        lines.append(
            f"{split}: {len(rs)} pairs from {len({r['scene'] for r in rs})} scene(s), "
            f"gt {dict(Counter(r['gt'] for r in rs))}"
        )
        lines.append(" overlap (min of both directions)")
        counts, _ = np.histogram(overlaps, OVERLAP_BINS)
        labels = [f"[{a:.1f},{b:.1f})" for a, b in itertools.pairwise(OVERLAP_BINS)]
        lines += _bars(counts, labels)
        strata = Counter(scale_stratum(r["scale_ratio"]) for r in rs)
        names = SCALE_STRATUM_NAMES
        lines.append(" overlap scale ratio (paper Eq. 5)")
        lines += _bars([strata.get(s, 0) for s in names], names)
    return "\n".join(lines)


def plot(records: list[dict], path: Path) -> Path:
    """Histograms of overlap and (log-scaled) scale ratio per split, saved as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for split in sorted({r["split"] for r in records}):
        rs = [r for r in records if r["split"] == split]
        axes[0].hist([r["overlap"] for r in rs], bins=OVERLAP_BINS, alpha=0.6, label=f"{split} ({len(rs)})")
        ratios = np.clip([r["scale_ratio"] for r in rs], 1, 64)
        axes[1].hist(ratios, bins=np.geomspace(1, 16, 25), alpha=0.6, label=split)
    axes[0].set(xlabel="overlap = min(overlap0, overlap1)", ylabel="pairs", title="overlap")
    axes[1].set(xlabel="scale ratio (Eq. 5)", xscale="log", title="overlap scale ratio")
    for edge in (2, 3, 4):
        axes[1].axvline(edge, color="grey", lw=0.8, ls="--")
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
