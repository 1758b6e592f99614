"""``datagen synth``: render synthetic scenes in the MegaDepth layout (:mod:`datagen.synth`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from datagen.build.pipelines import load_pipeline
from datagen.cli.common import add_pipeline_arguments
from datagen.synth.generate import SynthSettings, write_synthetic


def add_synth(subparsers) -> None:
    """``datagen synth``; settings not given stay ``None``, for a ``--pipeline`` entry to fill."""
    p = subparsers.add_parser(
        "synth",
        help="render synthetic scenes (MegaDepth layout)",
        description="Render synthetic scenes with open3d on the CPU and write them in the MegaDepth "
        "layout: images, z-depth .h5, and a COLMAP model written with pycolmap.",
    )
    p.add_argument("--out", type=Path, help="output folder")
    add_pipeline_arguments(p, "the settings")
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
    p.set_defaults(run=run_synth)


def run_synth(args: argparse.Namespace) -> int:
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
        synth_config = SynthSettings(**config)
    except (TypeError, ValueError) as e:  # an unknown or out-of-range setting (a pipeline's `synth:`)
        raise SystemExit(f"error: synth settings: {e}") from None
    ids = write_synthetic(out, synth_config, progress=not args.quiet, workers=args.workers)
    print(
        f"{len(ids)} synthetic scenes in {out} (MegaDepth layout); read them with "
        f"`datagen inspect --source synthetic --root {out}`"
    )
    return 0
