"""``datagen show``: draw pairs of a build with their boxes."""

from __future__ import annotations

import argparse
from pathlib import Path

from datagen.cli.common import SHARDS_HELP


def add_show(subparsers) -> None:
    """``datagen show``: which pairs are drawn, and where."""
    p = subparsers.add_parser(
        "show",
        help="draw pairs of a build with their boxes",
        description="Draw random pairs from a build's shards with their ground-truth boxes to a PNG.",
    )
    p.add_argument("out", help=SHARDS_HELP)
    p.add_argument("--n", type=int, default=8, help="pairs to draw (default 8)")
    p.add_argument("--split", help="only this split of a build folder")
    p.add_argument("--seed", type=int, default=0, help="which pairs (default 0)")
    p.add_argument("--png", type=Path, help="output PNG (default OUT/show.png, or ./show.png for a URL or shards)")
    p.set_defaults(run=run_show)


def run_show(args: argparse.Namespace) -> int:
    from datagen.report.show import show

    path, drawn = show(args.out, args.n, args.split, args.seed, args.png)
    print(f"{drawn} pairs drawn to {path}")
    return 0
