"""``oetr pairs``: a pairs file in hloc's format for the images of a folder, without retrieval."""

from __future__ import annotations

from pathlib import Path

from oetr.cli_common import CommandError
from oetr.hloc_pairs import exhaustive_pairs, folder_images, sequential_pairs, write_pairs


def add_pairs(subparsers) -> None:
    p = subparsers.add_parser(
        "pairs",
        help="write a pairs file for the images of a folder (exhaustive or sequential)",
        description="List the images under --images (sub-folders included, sorted by name) and write the "
        "pairs to match, 'name0 name1' a line (hloc's format): every pair (--exhaustive), or each image with "
        "the next N in name order (--sequential N).",
    )
    p.add_argument("--images", type=Path, required=True, metavar="DIR", help="the image folder")
    p.add_argument("--out", type=Path, required=True, metavar="FILE", help="the pairs file to write")
    how = p.add_mutually_exclusive_group(required=True)
    how.add_argument("--exhaustive", action="store_true", help="every pair of images once")
    how.add_argument("--sequential", type=int, metavar="N", help="each image with the next N in name order")
    p.set_defaults(run=run_pairs)


def run_pairs(args) -> int:
    names = folder_images(args.images)
    if len(names) < 2:
        raise CommandError(f"{args.images}: {len(names)} image(s) found, a pair needs 2")
    pairs = exhaustive_pairs(names) if args.exhaustive else sequential_pairs(names, args.sequential)
    try:
        write_pairs(args.out, pairs)
    except OSError as e:
        raise CommandError(f"{args.out}: cannot write the pairs file ({e.strerror or e})") from e
    print(f"wrote {len(pairs)} pairs of {len(names)} images to {args.out}")
    return 0
