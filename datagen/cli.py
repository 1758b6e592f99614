"""``datagen``: render synthetic scenes, reconstruct photo collections, read and check scene sources, build shards,
show and count them.

Every command prints one clear line and exits with status 2 on bad input or a refused file operation
(disk full, read-only folder, permissions), and 130 when interrupted (143 for SIGTERM, which is handled as
Ctrl-C); details are logged.

Each subcommand is a ``cmd_<name>(args) -> int`` (its run) and an ``add_<name>(subparsers)`` (its options), as
:mod:`oetr.cli` spells them; the commands that read scenes share :func:`add_source_arguments`. Over 300 lines:
the six subcommands, runs and options, are still one module; one module per subcommand, as in :mod:`oetr.cli`,
is the split left to do.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
from pathlib import Path

from datagen import __version__
from datagen.build.pipelines import find_pipelines_file, load_pipeline
from datagen.config import BuildConfig, add_build_arguments, flag_values
from datagen.errors import BadInputError, ClusterError, SkipCounter
from datagen.report.tables import print_build_summary, print_scene_table
from datagen.scene import select_scenes
from datagen.sources import load_scenes, open_source
from datagen.synth.generate import SynthConfig, write_synthetic
from oetr.utils.files import os_error_line
from oetr.utils.signals import report_interrupt, sigterm_as_interrupt

# What `show` and `stats` read; a string, not a Path, which would turn s3://bucket into s3:/bucket.
SHARDS_HELP = "a build folder, local or a URL (s3://bucket/prefix), or shard files, a glob or a URL of them"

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
    g.add_argument(
        "--depth",
        choices=["geometric", "photometric", "points", "none"],
        help="colmap: which dense depth maps (points: interpolated from each view's SfM points)",
    )
    g.add_argument(
        "--undistort-to",
        type=Path,
        help="colmap: undistort workspaces with distorted cameras into this folder and read those",
    )


def source_settings(args: argparse.Namespace) -> tuple[str, str, dict, dict]:
    """``(source, root, source options, pipeline settings)`` from the flags and ``--pipeline``
    (flags win). A synthetic pipeline's ``synth`` section becomes the source's options."""
    settings: dict = load_pipeline(args.pipeline, args.pipelines) if args.pipeline else {}
    name = args.source or settings.get("source")
    root = args.root or settings.get("root")
    if name is None or root is None:
        raise SystemExit("error: give --source and --root, or --pipeline NAME")
    options = dict(settings.get("options") or {})
    if name == "synthetic":
        options.update(settings.get("synth") or {})
    for flag, owner in SOURCE_OPTION_FLAGS.items():
        value = getattr(args, flag)
        if value is not None and owner == name:
            options[flag] = str(value) if isinstance(value, Path) else value
    return name, str(root), options, settings


def source_from_arguments(args: argparse.Namespace):
    """The source named by the flags, and the selected scene ids."""
    name, root, options, _ = source_settings(args)
    source = open_source(name, root, **options)
    return source, select_scenes(source.scene_ids(), args.scenes, source.root)


def cmd_synth(args: argparse.Namespace) -> int:
    settings = load_pipeline(args.pipeline, args.pipelines) if args.pipeline else {}
    config = dict(settings.get("synth") or {})
    for key in ("scenes", "views", "seed", "long_side", "textures", "supersample", "photo_split", "planar_share",
                "photometric", "planar_distance", "max_tilt", "appearance_share"):  # fmt: skip
        value = getattr(args, key)
        if value is not None:
            config[key] = str(value) if key == "textures" else value
    out = args.out or (Path(settings["root"]) if "root" in settings else None)
    if out is None:
        raise SystemExit("error: give --out DIR (or --pipeline NAME)")
    try:
        synth_config = SynthConfig(**config)
    except (TypeError, ValueError) as e:  # an unknown or out-of-range setting (a pipeline's `synth:`)
        raise SystemExit(f"error: synth settings: {e}") from None
    ids = write_synthetic(out, synth_config, progress=not args.quiet, workers=args.workers)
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


def cmd_build(args: argparse.Namespace) -> int:
    from datagen.build.run import run_build

    name, root, options, settings = source_settings(args)
    values = dict(settings.get("build") or {})
    unknown = sorted(set(values) - {f.name for f in dataclasses.fields(BuildConfig)})
    if unknown:
        file = find_pipelines_file(args.pipelines)
        raise BadInputError(
            file, f"pipeline {args.pipeline!r}: unknown build settings {', '.join(unknown)}", "bad-pipelines"
        )
    values.update(flag_values(args))
    out = args.out or settings.get("out")
    if out is None:
        raise SystemExit("error: give --out DIR (or a pipeline with an 'out' entry)")
    config = BuildConfig(source=name, root=root, source_options=options, scenes=args.scenes, **values)
    if args.executor == "ray":
        from datagen.build.ray import MISSING, ray_available

        if not ray_available():
            print(f"error: {MISSING}", file=sys.stderr)
            return 2
    elif args.ray_address:
        print("error: --ray-address needs --executor ray", file=sys.stderr)
        return 2
    if args.score_chunk is not None and args.score_chunk < 1:
        print("error: --score-chunk must be at least 1", file=sys.stderr)
        return 2
    manifest = run_build(
        config,
        out,
        workers=args.workers,
        overwrite=args.overwrite,
        progress=not args.quiet,
        executor=args.executor,
        ray_address=args.ray_address,
        stage=args.stage,
        score_chunk=args.score_chunk,
    )
    print_build_summary(manifest)
    shards = ", ".join(f"{split}/ {len(info['shards'])} shard(s)" for split, info in sorted(manifest["splits"].items()))
    print(f"{manifest['pairs']} pairs in {out} (pairs.jsonl, manifest.json, {shards})")
    return 0 if manifest["pairs"] else 2


def cmd_reconstruct(args: argparse.Namespace) -> int:
    from datagen.photos.config import SfMConfig
    from datagen.photos.report import table
    from datagen.photos.run import run_reconstruct
    from datagen.photos.scene import SceneResult

    settings = dict((load_pipeline(args.pipeline, args.pipelines) if args.pipeline else {}).get("reconstruct") or {})
    out = args.out or settings.pop("out", None)
    settings.pop("out", None)
    settings.update(flag_values(args, SfMConfig))
    if args.photos is not None:
        settings["photos"] = str(args.photos)
    if args.scenes:
        settings["scenes"] = args.scenes
    problem = None
    if out is None or "photos" not in settings:
        problem = "give --photos DIR and --out DIR (or --pipeline NAME with a 'reconstruct' entry)"
    elif args.workers < 1:
        problem = "--workers must be at least 1"
    else:
        try:
            config = SfMConfig(**settings)
        except (TypeError, ValueError) as e:  # an unknown or out-of-range setting (a pipeline's `reconstruct:`)
            problem = f"reconstruct settings: {e}"
    if problem is None and args.executor == "ray":
        from datagen.build.ray import MISSING, ray_available

        problem = None if ray_available() else MISSING
    if problem is not None:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    report = run_reconstruct(
        config, out, args.workers, args.executor, args.ray_address, args.overwrite, progress=not args.quiet
    )
    print(table([SceneResult(**r) for r in report["results"]], report["bad_input"]))
    print(
        f"{report['passed']} of {report['scenes']} scenes passed the quality gate and are COLMAP workspaces in "
        f"{report['workspaces']} (report.md and report.json in {out}); build shards with "
        f"`datagen build --source colmap --root {report['workspaces']} --out SHARDS`"
    )
    return 0 if report["passed"] else 2


def cmd_show(args: argparse.Namespace) -> int:
    from datagen.report.show import show

    path, drawn = show(args.out, args.n, args.split, args.seed, args.png)
    print(f"{drawn} pairs drawn to {path}")
    return 0


def cmd_stats(args: argparse.Namespace) -> int:
    from datagen.report.show import default_output
    from datagen.report.stats import plot, read_records, summarize

    records = read_records(args.out)
    print(summarize(records))
    if not args.no_plot:
        print(f"histograms plotted to {plot(records, args.png or default_output(args.out, 'stats.png'))}")
    return 0


def add_synth(subparsers) -> None:
    """``datagen synth``; settings not given stay ``None``, for a ``--pipeline`` entry to fill."""
    p = subparsers.add_parser(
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
    p.add_argument(
        "--photo-split",
        dest="photo_split",
        choices=["train", "heldout", "all"],
        help="which --textures photos: the training set, the held-out fifth (for evaluation), or all (default)",
    )
    p.add_argument(
        "--planar-share",
        dest="planar_share",
        type=float,
        help="share of scenes that are planar photo-mosaic worlds (zoom, tilt, roll; default 0)",
    )
    p.add_argument("--photometric", type=float, help="per-view exposure change: gain within 1 +- this (default 0.15)")
    p.add_argument(
        "--planar-distance",
        dest="planar_distance",
        type=float,
        nargs=2,
        metavar=("NEAR", "FAR"),
        help="camera distances to a planar world, log-uniform; FAR/NEAR is the largest zoom (default 0.7 5.6)",
    )
    p.add_argument(
        "--max-tilt",
        dest="max_tilt",
        type=float,
        help="largest angle in degrees between a planar-world camera and the plane's normal (default 50)",
    )
    p.add_argument(
        "--appearance-share",
        dest="appearance_share",
        type=float,
        help="share of views seen at night, by a thermal-like sensor or with low texture (default 0)",
    )
    p.add_argument("--workers", type=int, default=1, help="processes rendering scenes in parallel (default 1)")
    p.set_defaults(func=cmd_synth)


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
    p.set_defaults(func=cmd_inspect)


def add_build(subparsers) -> None:
    """``datagen build``: the scene source, the build settings (:func:`datagen.config.add_build_arguments`), and
    how scenes are run."""
    p = subparsers.add_parser(
        "build",
        help="compute ground-truth overlap boxes and write webdataset shards",
        description="Turn scenes into image pairs with ground-truth overlap boxes (dense depth "
        "reprojection, or covisible sparse points), sampled over overlap bins, split into "
        "train/val (IMC2021 scenes kept out), and written as webdataset shards with "
        "pairs.jsonl and manifest.json. Re-running resumes; a different configuration into "
        "the same folder is refused unless --overwrite.",
    )
    add_source_arguments(p)
    # A string, not a Path: Path would turn s3://bucket into s3:/bucket
    p.add_argument("--out", help="output folder, or a URL fsspec reaches (s3://bucket/prefix; pip install 'oetr[s3]')")
    p.add_argument(
        "--stage",
        type=Path,
        metavar="DIR",
        help="with a URL --out: the local folder the build is made in before upload "
        "(default: one per URL in ~/.cache/oetr/stage)",
    )
    add_build_arguments(p)
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        help="processes building scenes, a huge scene's scoring spread over them (default 1)",
    )
    # Not build settings: how the scenes are run never changes the output (nor build.json).
    p.add_argument(
        "--executor",
        choices=["local", "ray"],
        default="local",
        help="run scenes in local worker processes (default) or as Ray tasks (pip install 'oetr[ray]')",
    )
    p.add_argument(
        "--ray-address",
        metavar="ADDR",
        help="with --executor ray: the cluster to join (default: a local Ray instance with --workers CPUs)",
    )
    p.add_argument(
        "--score-chunk",
        type=int,
        metavar="N",
        help="a scene with more candidate pairs than N has them scored by several jobs of at most N "
        "(default 500), so that one huge scene spreads over the workers (--workers 2 or more) or the cluster; "
        "Ray cuts a scene only past a CPU's share of the candidates left to score",
    )
    p.add_argument("--overwrite", action="store_true", help="replace a build made with another configuration")
    p.set_defaults(func=cmd_build)


def add_reconstruct(subparsers) -> None:
    """``datagen reconstruct``: photo collections -> COLMAP workspaces (:mod:`datagen.photos`)."""
    from datagen.photos.config import SfMConfig

    p = subparsers.add_parser(
        "reconstruct",
        help="reconstruct photo collections (one folder a scene) into COLMAP workspaces for datagen build",
        description="For each photo collection under --photos (<scene>/images/ or <scene>/ holding the photos): "
        "choose pairs (exhaustive for small scenes, retrieval above), match them (SIFT, no overlap guidance), map "
        "with pycolmap (one self-calibrated camera per device), keep the largest model, check its quality "
        "(registered share, reprojection error, track length, points per image) and lay a passing one out as an "
        "undistorted COLMAP workspace in OUT/workspaces/<scene>. Writes OUT/report.md and report.json (per scene: "
        "registered, points, track length, error, pairs, seconds). Resumes scene by scene; other settings into "
        "the same folder are refused unless --overwrite. Then: datagen build --source colmap --root "
        "OUT/workspaces.",
    )
    p.add_argument("--photos", type=Path, help="the folder of photo collections (one sub-folder a scene)")
    p.add_argument("--out", type=Path, help="output folder")
    p.add_argument("--scenes", nargs="+", metavar="ID", help="only these scenes (default: all found)")
    p.add_argument("--pipeline", help="take the settings of this pipelines.yaml entry's 'reconstruct' section")
    p.add_argument("--pipelines", type=Path, help="pipelines file (default: ./pipelines.yaml)")
    add_build_arguments(p, SfMConfig)
    p.add_argument("--workers", type=int, default=1, help="scenes reconstructed in parallel (default 1)")
    p.add_argument(
        "--executor",
        choices=["local", "ray"],
        default="local",
        help="run scenes here (default) or as Ray tasks (pip install 'oetr[ray]'; OUT must be a folder every node "
        "sees)",
    )
    p.add_argument("--ray-address", metavar="ADDR", help="with --executor ray: the cluster to join")
    p.add_argument("--overwrite", action="store_true", help="replace a folder reconstructed with other settings")
    p.set_defaults(func=cmd_reconstruct)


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
    p.set_defaults(func=cmd_show)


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
    p.set_defaults(func=cmd_stats)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="datagen", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log every skipped item")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bars, warnings only")
    subparsers = parser.add_subparsers(dest="command", required=True)
    add_synth(subparsers)
    add_inspect(subparsers)
    add_build(subparsers)
    add_reconstruct(subparsers)
    add_show(subparsers)
    add_stats(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    level = logging.DEBUG if args.verbose else logging.WARNING
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    try:
        with sigterm_as_interrupt():
            return args.func(args)
    except BadInputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # disk full, read-only folder, permissions: the system said no, in one line
        print(f"error: {os_error_line(e)}", file=sys.stderr)
        return 2
    except ClusterError as e:
        print(f"error: {e}; finished scenes are kept, run the same command again to resume", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:  # Ctrl-C, or SIGTERM
        return report_interrupt(e, "error: interrupted; finished scenes are kept, run the same command again to resume")


if __name__ == "__main__":
    sys.exit(main())
