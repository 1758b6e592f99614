"""``datagen build``: scenes -> pairs with ground-truth boxes -> webdataset shards (:mod:`datagen.build`)."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from datagen.build.pipelines import find_pipelines_file
from datagen.cli.common import add_source_arguments, source_settings
from datagen.config import BuildSettings, add_build_arguments, flag_values
from datagen.errors import BadInputError, UsageError
from datagen.report.tables import print_build_summary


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
    p.set_defaults(run=run_build_command)


def run_build_command(args: argparse.Namespace) -> int:
    from datagen.build.run import run_build

    name, root, options, settings = source_settings(args)
    values = dict(settings.get("build") or {})
    unknown = sorted(set(values) - {f.name for f in dataclasses.fields(BuildSettings)})
    if unknown:
        file = find_pipelines_file(args.pipelines)
        raise BadInputError(
            file, f"pipeline {args.pipeline!r}: unknown build settings {', '.join(unknown)}", "bad-pipelines"
        )
    values.update(flag_values(args))
    out = args.out or settings.get("out")
    if out is None:
        raise UsageError("give --out DIR (or a pipeline with an 'out' entry)")
    config = BuildSettings(source=name, root=root, source_options=options, scenes=args.scenes, **values)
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
