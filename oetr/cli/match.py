"""``oetr match``: match the pairs of a pairs file, guided by overlap boxes, into hloc's ``features.h5``
and ``matches.h5`` (:func:`oetr.hloc.match.match_pairs`)."""

from __future__ import annotations

from pathlib import Path

from oetr.cli.common import (
    CommandError,
    add_guidance_options,
    add_matcher_options,
    build_matcher,
    build_overlap_sources,
    check_max_pixels,
    check_options,
    guidance_settings,
)
from oetr.guidance.modes import MODEL, OverlapSources
from oetr.hloc.match import MATCH_MODES, MatchSettings, match_pairs, summary_text
from oetr.hloc.pair_lists import read_pairs
from oetr.matchers.tiled import tiled_matcher
from oetr.utils.device import torch_device

TILE_SIZE = 2048  # px: SIFT's scale space of a 2048 x 2048 tile takes about 0.9 GB (oetr/matchers/tiled.py)
MIN_TILE_SIZE = 512  # px: tiles of a 256-px overlap need room beyond it


def add_match(subparsers) -> None:
    p = subparsers.add_parser(
        "match",
        help="match image pairs guided by overlap boxes into hloc's features.h5 and matches.h5",
        description="Match every pair of --pairs (hloc's format: 'name0 name1' a line, names relative to "
        "--images), each guided by its overlap boxes (--overlap model: an OETR network; matches: a "
        "low-resolution first matching pass; none: whole images), and write features.h5, matches.h5 (hloc's "
        "layout, one keypoint set per image: matched keypoints of all its pairs, merged within "
        "--merge-radius) and summary.json into --out. Symbolic links inside --images are followed, files and folders "
        "alike; names are paths under --images, without '..' parts.",
    )
    p.add_argument("--images", type=Path, required=True, metavar="DIR", help="the folder the names are relative to")
    p.add_argument("--pairs", type=Path, required=True, metavar="FILE", help="pairs file: 'name0 name1' a line")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    p.add_argument(
        "--overlap", choices=MATCH_MODES, default=MODEL, help="what guides matching (default model: the network)"
    )
    add_guidance_options(p, MatchSettings)
    add_matcher_options(p)
    p.add_argument(
        "--tile-size",
        type=int,
        default=TILE_SIZE,
        metavar="PX",
        help="what the matcher detects on (an image, a resolution level, a crop) is detected in overlapping tiles "
        f"of at most this long side when larger, one at a time (memory of one tile; default {TILE_SIZE}; 0: never)",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=run_match)


def run_match(args) -> int:
    """Match, write the files into ``--out`` and print the summary."""
    check_options(args, [args.overlap])
    check_max_pixels(args)
    if args.tile_size and args.tile_size < MIN_TILE_SIZE:
        raise CommandError(f"--tile-size must be 0 (never) or at least {MIN_TILE_SIZE} px, got {args.tile_size}")
    settings = guidance_settings(args, MatchSettings, overlap=args.overlap)
    pairs = read_pairs(args.pairs)
    device = torch_device(args.device)
    matcher = build_matcher(args, device)
    if args.tile_size:
        matcher = tiled_matcher(matcher, args.tile_size)
    model, first_pass = build_overlap_sources(args, [args.overlap], device)
    checkpoint = None if args.overlap != MODEL else str(args.checkpoint or "shipped lite")
    info = {"matcher": matcher.settings, "checkpoint": checkpoint}
    if first_pass is not None:
        info["first_pass"] = first_pass.settings()
    summary = match_pairs(
        args.images,
        pairs,
        args.out,
        matcher,
        settings,
        OverlapSources(model=model, first_pass=first_pass),
        progress=not args.quiet,
        info=info,
    )
    print(summary_text(summary))
    return 0
