"""``datagen reconstruct``: photo collections -> gated COLMAP workspaces (:mod:`datagen.photos`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from datagen.build.pipelines import load_pipeline
from datagen.cli.common import add_pipeline_arguments
from datagen.config import add_build_arguments, flag_values


def add_reconstruct(subparsers) -> None:
    """``datagen reconstruct``: photo collections -> COLMAP workspaces (:mod:`datagen.photos`)."""
    from datagen.photos.config import SfMSettings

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
    add_pipeline_arguments(p, "the settings of the 'reconstruct' section")
    add_build_arguments(p, SfMSettings)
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
    p.set_defaults(run=run_reconstruct_command)


def run_reconstruct_command(args: argparse.Namespace) -> int:
    from datagen.photos.config import SfMSettings
    from datagen.photos.report import table
    from datagen.photos.run import run_reconstruct
    from datagen.photos.scene import SceneResult

    settings = dict((load_pipeline(args.pipeline, args.pipelines) if args.pipeline else {}).get("reconstruct") or {})
    out = args.out or settings.pop("out", None)
    settings.pop("out", None)
    settings.update(flag_values(args, SfMSettings))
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
            config = SfMSettings(**settings)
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
