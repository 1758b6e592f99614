"""``datagen stats``: the overlap and scale-ratio histograms of a build."""

from __future__ import annotations

import argparse
from pathlib import Path

from datagen.cli.common import SHARDS_HELP


def add_stats(subparsers) -> None:
    """``datagen stats``: the build, and where its histograms are plotted."""
    p = subparsers.add_parser(
        "stats",
        help="overlap and scale-ratio histograms of a build",
        description="Print and plot the overlap and scale-ratio distributions of a build, per split.",
    )
    p.add_argument("out", help=f"{SHARDS_HELP}; a build folder's pairs.jsonl is read, shards are read through")
    p.add_argument("--png", type=Path, help="output PNG (default OUT/stats.png, or ./stats.png for a URL or shards)")
    p.add_argument("--no-plot", action="store_true", help="print only")
    p.set_defaults(run=run_stats)


def run_stats(args: argparse.Namespace) -> int:
    from datagen.report.show import default_output
    from datagen.report.stats import plot, read_records, summarize

    records = read_records(args.out)
    print(summarize(records))
    if not args.no_plot:
        print(f"histograms plotted to {plot(records, args.png or default_output(args.out, 'stats.png'))}")
    return 0
