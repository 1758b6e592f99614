"""``datagen stats``: overlap and scale-ratio distributions of a build, printed and plotted."""

from __future__ import annotations

import itertools
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import asdict
from pathlib import Path

import numpy as np

from datagen.errors import BadInputError, SkipCounter, logger
from oetr.data.records import META_FIELD, PairRecord
from oetr.data.shard_samples import ShardReadError, SkipLog, readable_samples
from oetr.data.shard_specs import ShardSpecError, is_build_folder, read_build_file, resolve_shards
from oetr.geometry.boxes import SCALE_STRATUM_NAMES, scale_stratum

OVERLAP_BINS = np.linspace(0.0, 1.0, 11)


def read_records(out: str | Path) -> list[dict]:
    """The valid records of a build: its ``pairs.jsonl`` (a local folder or a URL), or the ``meta.json`` of
    every sample of shard files, patterns or URLs (each shard is read through). Records are checked as
    shard records are; a bad one is logged and counted, and not one valid record is an error."""
    spec = str(out)
    try:
        if is_build_folder(out):
            where = f"{spec.rstrip('/')}/pairs.jsonl"
            try:
                text = read_build_file(out, "pairs.jsonl")
            except FileNotFoundError:
                raise BadInputError(out, "no pairs.jsonl; run `datagen build` first", "no-pairs") from None
            except (OSError, UnicodeDecodeError) as e:
                raise BadInputError(where, f"cannot read it ({e})", "unreadable") from e
            lines = ((f"{where}:{n}", line) for n, line in enumerate(text.splitlines(), 1) if line.strip())
            return _valid_records(where, lines)
        return _valid_records(spec, _shard_records(resolve_shards(spec).urls))
    except ShardSpecError as e:
        raise BadInputError(out, str(e).removeprefix(f"{spec}: "), "bad-shards") from e
    except ShardReadError as e:
        raise BadInputError(out, str(e), "unreadable-shards") from e


def _shard_records(urls: list[str]) -> Iterator[tuple[str, bytes | None]]:
    """``(url:key, its meta.json)`` of each sample of the shards; a broken shard is logged and skipped."""
    skips = SkipLog("shards")
    for raw in readable_samples(urls, skips):
        skips.good()
        yield f"{raw.get('__url__', '?')}:{raw.get('__key__', '?')}", raw.get(META_FIELD)


def _valid_records(where: str, records: Iterable[tuple[str, str | bytes | None]]) -> list[dict]:
    """The valid ones of ``(where each is, its JSON text)``; the others are logged and counted."""
    valid, bad = [], SkipCounter()
    for name, text in records:
        try:
            if text is None:
                raise ValueError(f"no {META_FIELD}")
            valid.append(asdict(PairRecord.from_json(text)))
        except ValueError as e:
            bad.skip(BadInputError(name, str(e), "bad-record"))
    if bad.total:
        logger.warning("%s: %d bad record(s) skipped (%s)", where, bad.total, bad.as_dict())
    if not valid:
        raise BadInputError(where, f"no valid pair record ({bad.total} bad)", "no-pairs")
    return valid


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
