"""``datagen``: render synthetic scenes, read and check scene sources (and, later, build shards).

Every command prints one clear line and exits with status 2 on bad input; details are logged.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from datagen import __version__
from datagen.errors import BadInputError, SkipCounter
from datagen.pipelines import load_pipeline
from datagen.scene import select_scenes
from datagen.sources import load_scenes, open_source
from datagen.sources.synthetic import SynthConfig, write_synthetic

SOURCE_OPTION_FLAGS = {  # CLI flag -> source constructor option
    "trust_pickle": "megadepth",
    "scene_info": "megadepth",
    "model_dir": "colmap",
    "image_dir": "colmap",
    "depth": "colmap",
    "undistort_to": "colmap",
}


def add_source_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags that pick a source and its scenes (shared by every command that reads scenes)."""
    g = parser.add_argument_group("scene source")
    g.add_argument("--pipeline", help="take source, root and options from this pipelines.yaml entry")
    g.add_argument("--pipelines", type=Path, help="pipelines file (default: ./pipelines.yaml)")
    g.add_argument("--source", choices=["megadepth", "colmap", "synthetic"], help="input layout")
    g.add_argument("--root", type=Path, help="dataset root (MegaDepth root, COLMAP workspace, synthetic folder)")
    g.add_argument("--scenes", nargs="+", metavar="ID", help="only these scenes (default: all found)")
    g.add_argument(
        "--trust-pickle",
        action="store_true",
        default=None,
        help="megadepth: allow reading scene_info .npz files (pickled objects; trusted files only)",
    )
    g.add_argument("--scene-info", type=Path, help="megadepth: a scene_info .npz file or folder of them")
    g.add_argument("--model-dir", type=Path, help="colmap: model folder, if not sparse/, sparse/0/, ...")
    g.add_argument("--image-dir", type=Path, help="colmap: image folder (default: images)")
    g.add_argument("--depth", choices=["geometric", "photometric", "none"], help="colmap: which dense depth maps")
    g.add_argument(
        "--undistort-to",
        type=Path,
        help="colmap: undistort workspaces with distorted cameras into this folder and read those",
    )


def source_from_arguments(args: argparse.Namespace):
    """Build the source named by the flags (or by ``--pipeline``, flags winning)."""
    settings: dict = load_pipeline(args.pipeline, args.pipelines) if args.pipeline else {}
    name = args.source or settings.get("source")
    root = args.root or settings.get("root")
    if name is None or root is None:
        raise SystemExit("error: give --source and --root, or --pipeline NAME")
    options = dict(settings.get("options") or {})
    for flag, owner in SOURCE_OPTION_FLAGS.items():
        value = getattr(args, flag)
        if value is not None and owner == name:
            options[flag] = value
    options = {k: v for k, v in options.items() if SOURCE_OPTION_FLAGS.get(k) in (None, name)}
    source = open_source(name, root, **options)
    return source, select_scenes(source.scene_ids(), args.scenes, source.root)


def cmd_synth(args: argparse.Namespace) -> int:
    settings = load_pipeline(args.pipeline, args.pipelines) if args.pipeline else {}
    config = dict(settings.get("synth") or {})
    for key in ("scenes", "views", "seed", "long_side", "textures", "supersample"):
        value = getattr(args, key)
        if value is not None:
            config[key] = str(value) if key == "textures" else value
    out = args.out or (Path(settings["root"]) if "root" in settings else None)
    if out is None:
        raise SystemExit("error: give --out DIR (or --pipeline NAME)")
    ids = write_synthetic(out, SynthConfig(**config), progress=not args.quiet)
    print(
        f"{len(ids)} synthetic scenes in {out} (MegaDepth layout); read them with "
        f"`datagen inspect --source synthetic --root {out}`"
    )
    return 0


def cmd_inspect(args: argparse.Namespace) -> int:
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
    _print_table(rows)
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
        from datagen.preview import write_sheets

        print(f"preview written to {write_sheets(scenes[: args.preview_scenes], args.preview)}")
    return 0 if rows else 2


def _print_table(rows: list[dict]) -> None:
    headers = ["scene", "views", "with_depth", "points3D", "covisible_pairs", "skipped"]
    cells = [
        [str(r[h]) if h != "skipped" else (", ".join(f"{k}={v}" for k, v in r[h].items()) or "-") for h in headers]
        for r in rows
    ]
    widths = [max(len(h), *(len(c[i]) for c in cells)) if cells else len(h) for i, h in enumerate(headers)]
    print("  ".join(h.ljust(w) for h, w in zip(headers, widths, strict=True)))
    for c in cells:
        print("  ".join(x.ljust(w) for x, w in zip(c, widths, strict=True)))
    total_views = sum(r["views"] for r in rows)
    print(f"{len(rows)} scene(s), {total_views} views")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="datagen", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log every skipped item")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bars, warnings only")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser(
        "synth",
        help="render synthetic scenes (MegaDepth layout)",
        description="Render synthetic scenes with open3d on the CPU and write them in the MegaDepth "
        "layout: images, z-depth .h5, and a COLMAP model written with pycolmap.",
    )
    p.add_argument("--out", type=Path, help="output folder")
    p.add_argument("--pipeline", help="take the settings of this pipelines.yaml entry")
    p.add_argument("--pipelines", type=Path, help="pipelines file (default: ./pipelines.yaml)")
    p.add_argument("--scenes", type=int, help="number of scenes (default 3)")
    p.add_argument("--views", type=int, help="views per scene (default 8)")
    p.add_argument("--seed", type=int, help="random seed (default 0); same seed, same files")
    p.add_argument("--long-side", dest="long_side", type=int, help="long image side in pixels (default 640)")
    p.add_argument("--textures", type=Path, help="folder of photos to texture surfaces with (default: procedural)")
    p.add_argument("--supersample", type=int, help="colour rays per pixel side (default 2)")
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser(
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
    p.set_defaults(func=cmd_inspect)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    level = logging.DEBUG if args.verbose else logging.WARNING
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args)
    except BadInputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
