"""``datagen inspect``: read scenes from a source, check them and print what was found."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from datagen import __version__
from datagen.cli.common import add_source_arguments, source_from_arguments
from datagen.errors import BadInputError, SkipCounter
from datagen.report.tables import print_scene_table
from datagen.sources import load_scenes


def add_inspect(subparsers) -> None:
    """``datagen inspect``: the scene source, and what is checked."""
    p = subparsers.add_parser(
        "inspect",
        help="read scenes from a source and report what was found",
        description="Read scenes from a source, optionally check every image and depth file, and "
        "print a table (views, depth, sparse points, covisible pairs, skips).",
    )
    add_source_arguments(p)
    p.add_argument(
        "--check",
        choices=["none", "depth", "all"],
        default="depth",
        help="read and check depth maps (default), also decode every image (all), or nothing",
    )
    p.add_argument("--json", type=Path, help="write the summary as JSON here")
    p.add_argument("--preview", type=Path, help="write a contact sheet (images and depth) to this PNG")
    p.add_argument("--preview-scenes", type=int, default=3, help="scenes in the contact sheet (default 3)")
    p.set_defaults(run=run_inspect)


def run_inspect(args: argparse.Namespace) -> int:
    source, scene_ids = source_from_arguments(args)
    scene_skips = SkipCounter()
    rows, scenes = [], []
    for scene in load_scenes(source, scene_ids, scene_skips):
        if args.check != "none":
            try:
                scene = scene.validated(images=args.check == "all", depth=True)
            except BadInputError as e:
                scene_skips.skip(e)
                continue
        rows.append(scene.summary())
        scenes.append(scene)
    print_scene_table(rows)
    if scene_skips.total:
        print(f"{scene_skips.total} scene(s) skipped: {scene_skips.as_dict()}")
    report = {
        "source": source.name,
        "root": str(source.root),
        "version": __version__,
        "check": args.check,
        "scenes": rows,
        "skipped_scenes": scene_skips.as_dict(),
    }
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2))
        print(f"summary written to {args.json}")
    if args.preview and scenes:
        from datagen.report.preview import write_sheets

        print(f"preview written to {write_sheets(scenes[: args.preview_scenes], args.preview)}")
    return 0 if rows else 2
