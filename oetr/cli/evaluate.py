"""``oetr evaluate``: its arguments, their checks, and the run (:func:`oetr.eval.runner.run_evaluation`)."""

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
from oetr.data.images import MAX_PIXELS
from oetr.eval.settings import EvaluationSettings
from oetr.guidance.modes import MODEL, NONE, OVERLAP_MODES, check_modes
from oetr.utils.device import torch_device
from oetr.utils.settings_flags import comma_separated


def add_evaluate(subparsers) -> None:
    p = subparsers.add_parser(
        "evaluate",
        help="match image pairs with and without overlap guidance and measure the relative poses",
        description="Match every pair with each --overlap mode side by side (none: whole images; gt: "
        "guided by ground-truth boxes; model: guided by an OETR network's boxes; matches: guided by the tight "
        "boxes of the RANSAC inliers of a low-resolution first matching pass, the baseline to beat) and write "
        "report.json, report.md, pairs.jsonl, pose_error.png and matches/*.png into --out. Matches are "
        "cached (--cache), so re-running, adding a mode or changing the pose estimator matches only what is new.",
    )
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument(
        "--shards", metavar="SPEC", help="a datagen build folder, a shard .tar, or a glob / {000..009} pattern"
    )
    source.add_argument(
        "--pairs",
        type=Path,
        metavar="FILE",
        help="a pairs file: SuperGlue (name0 name1 rot0 rot1 K0 K1 T_0to1) or OETR assets "
        "(name0 name1 K0 K1 T_0to1 box0 box1), told apart by the number of fields",
    )
    p.add_argument(
        "--images", type=Path, metavar="DIR", help="with --pairs: the folder its image names are relative to"
    )
    p.add_argument("--split", help="with --shards on a build folder: the split to read (default val)")
    p.add_argument(
        "--overlap",
        action="append",
        type=comma_separated(OVERLAP_MODES, "overlap modes"),
        metavar="MODES",
        help="none, gt, model, matches: repeat or comma-separate to compare them on the same pairs (default none)",
    )
    add_guidance_options(p, EvaluationSettings)
    add_matcher_options(p)
    p.add_argument("--max-pairs", type=int, metavar="N", help="evaluate the first N pairs of the input only")
    p.add_argument(
        "--max-pixels",
        type=int,
        default=MAX_PIXELS,
        metavar="N",
        help=f"skip pairs with an image of more pixels, read from its header first (default {MAX_PIXELS:,})",
    )
    p.add_argument(
        "--match-pictures", type=int, default=3, metavar="N", help="draw the matches of the first N pairs (default 3)"
    )
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    p.add_argument(
        "--cache",
        type=Path,
        metavar="DIR",
        help="where matches are cached per pair, mode and matcher settings, and pose estimates per set of matches "
        "(in DIR/poses) (default OUT/cache; share one between output folders to reuse them across reports)",
    )
    p.add_argument(
        "--overwrite", action="store_true", help="match and estimate again, overwriting the cached matches and poses"
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=run_evaluate)


def _check_evaluate_args(args, modes: list[str]) -> None:
    from oetr.data.shard_specs import is_fsspec_url

    if args.pairs is not None and args.images is None:
        raise CommandError("--pairs needs --images DIR, the folder its image names are relative to")
    if args.shards is not None and args.images is not None:
        raise CommandError("--images goes with --pairs; shards hold their images")
    on_build = args.shards is not None and (Path(args.shards).is_dir() or is_fsspec_url(args.shards))
    if args.split is not None and not on_build:  # a URL may name a build folder: its manifest decides
        raise CommandError("--split goes with --shards on a build folder (it picks one of its splits)")
    check_options(args, modes)
    if args.max_pairs is not None and args.max_pairs < 1:
        raise CommandError("--max-pairs must be at least 1")
    if args.match_pictures < 0:
        raise CommandError("--match-pictures must not be negative")


def run_evaluate(args) -> int:
    """Evaluate, write the outputs into ``--out`` and print the markdown summary."""
    # The evaluation stack (shard reading, the runner, its report) loads only for this command, not for
    # every command that builds the parser (``oetr match``, ``oetr predict``, ...).
    from oetr.eval.cache import MatchCache
    from oetr.eval.inputs import open_pairs_file, open_shards
    from oetr.eval.report import markdown_report
    from oetr.eval.runner import run_evaluation

    modes = check_modes(dict.fromkeys(m for group in args.overlap or [[NONE]] for m in group))
    _check_evaluate_args(args, modes)
    settings = guidance_settings(args, EvaluationSettings)
    check_max_pixels(args)
    if args.shards is not None:
        pair_input = open_shards(args.shards, args.split or "val", max_pixels=args.max_pixels)
    else:
        pair_input = open_pairs_file(args.pairs, args.images, max_pixels=args.max_pixels)
    device = torch_device(args.device)
    model, first_pass = build_overlap_sources(args, modes, device)
    matcher = build_matcher(args, device)
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise CommandError(f"{args.out}: cannot create the output folder ({e.strerror or e})") from e
    cache = MatchCache(args.cache or args.out / "cache", overwrite=args.overwrite)
    checkpoint = args.checkpoint if args.checkpoint is not None or MODEL not in modes else "shipped lite"
    info = {"matcher": args.matcher, "max_keypoints": args.max_keypoints, "checkpoint": checkpoint}
    report = run_evaluation(
        pair_input,
        matcher,
        modes,
        args.out,
        settings,
        model=model,
        max_pairs=args.max_pairs,
        match_pictures=args.match_pictures,
        progress=not args.quiet,
        info={k: str(v) if isinstance(v, Path) else v for k, v in info.items()},
        first_pass=first_pass,
        cache=cache,
    )
    print(markdown_report(report))
    print(f"wrote report.json, report.md, pairs.jsonl, pose_error.png and matches/ into {args.out}")
    if report["pairs"] == 0:
        raise CommandError(f"no pair could be evaluated ({report['skipped']['count']} skipped, see report.json)")
    return 0
