"""``datagen synth``: render synthetic scenes in the MegaDepth layout (:mod:`datagen.synth`)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from datagen.build.pipelines import load_pipeline
from datagen.cli.common import add_pipeline_arguments
from datagen.synth.generate import (
    DISTANCE_LIMITS,
    INT_LIMITS,
    MAX_RENDER_SIDE,
    MAX_SCENE_PIXELS,
    NUMBER_LIMITS,
    SynthSettings,
    write_synthetic,
)


def _bounds(name: str) -> str:
    low, high = INT_LIMITS[name]
    return f"{low}..{high}"


def add_synth(subparsers) -> None:
    """``datagen synth``; settings not given stay ``None``, for a ``--pipeline`` entry to fill."""
    p = subparsers.add_parser(
        "synth",
        help="render synthetic scenes (MegaDepth layout)",
        description="Render synthetic scenes with open3d on the CPU and write them in the MegaDepth "
        "layout: images, z-depth .h5, and a COLMAP model written with pycolmap. Every setting has bounds, checked "
        f"before anything is rendered; also long side x supersample <= {MAX_RENDER_SIDE} px and views x long side^2 "
        f"<= {MAX_SCENE_PIXELS:,} (datagen/synth/generate.py).",
    )
    p.add_argument("--out", type=Path, help="output folder")
    add_pipeline_arguments(p, "the settings")
    p.add_argument("--scenes", type=int, help=f"number of scenes, {_bounds('scenes')} (default 3)")
    p.add_argument("--views", type=int, help=f"views per scene, {_bounds('views')} (default 8)")
    p.add_argument("--seed", type=int, help="random seed (default 0); same seed, same files")
    p.add_argument(
        "--long-side", dest="long_side", type=int, help=f"long image side, {_bounds('long_side')} px (default 640)"
    )
    p.add_argument("--textures", type=Path, help="folder of photos to texture surfaces with (default: procedural)")
    p.add_argument("--supersample", type=int, help=f"colour rays per pixel side, {_bounds('supersample')} (default 2)")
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
    p.add_argument(
        "--photometric",
        type=float,
        help="per-view exposure change: gain within 1 +- this, at most "
        f"{NUMBER_LIMITS['photometric'][1]} (default 0.15)",
    )
    p.add_argument(
        "--planar-distance",
        dest="planar_distance",
        type=float,
        nargs=2,
        metavar=("NEAR", "FAR"),
        help="camera distances to a planar world, log-uniform; FAR/NEAR is the largest zoom; "
        f"{DISTANCE_LIMITS['planar_distance'][0]} <= NEAR < FAR <= {DISTANCE_LIMITS['planar_distance'][1]} "
        "(default 0.7 5.6)",
    )
    p.add_argument(
        "--max-tilt",
        dest="max_tilt",
        type=float,
        help="largest angle in degrees between a planar-world camera and the plane's normal, at most "
        f"{NUMBER_LIMITS['max_tilt'][1]:g} (default 50)",
    )
    p.add_argument(
        "--appearance-share",
        dest="appearance_share",
        type=float,
        help="share of views seen at night, by a thermal-like sensor or with low texture (default 0)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        help="processes rendering scenes in parallel, at most one a core (default 1)",
    )
    p.set_defaults(run=run_synth)


def run_synth(args: argparse.Namespace) -> int:
    """Render the scenes; settings out of their bounds (:class:`SynthSettings`) are one line, exit status 2."""
    settings = load_pipeline(args.pipeline, args.pipelines) if args.pipeline else {}
    config = dict(settings.get("synth") or {})
    for key in ("scenes", "views", "seed", "long_side", "textures", "supersample", "photo_split", "planar_share",
                "photometric", "planar_distance", "max_tilt", "appearance_share"):  # fmt: skip
        value = getattr(args, key)
        if value is not None:
            config[key] = str(value) if key == "textures" else value
    out = args.out or (Path(settings["root"]) if "root" in settings else None)
    cores = os.cpu_count() or 1
    problem = None
    if out is None:
        problem = "give --out DIR (or --pipeline NAME)"
    elif not 1 <= args.workers <= cores:  # more processes than cores only wait for each other, each holding a scene
        problem = f"--workers must be in 1..{cores} (the cores), got {args.workers}"
    else:
        try:
            synth_config = SynthSettings(**config)
        except (TypeError, ValueError) as e:  # an unknown or out-of-range setting (a pipeline's `synth:`)
            problem = f"synth settings{f' (pipeline {args.pipeline!r})' if args.pipeline else ''}: {e}"
    if problem is not None:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    ids = write_synthetic(out, synth_config, progress=not args.quiet, workers=args.workers)
    print(
        f"{len(ids)} synthetic scenes in {out} (MegaDepth layout); read them with "
        f"`datagen inspect --source synthetic --root {out}`"
    )
    return 0
