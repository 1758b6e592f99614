"""``oetr box-report``: the box accuracy of a checkpoint on held-out shards (:mod:`oetr.eval.box_report`)."""

from __future__ import annotations

from pathlib import Path

from oetr.cli.common import CHECKPOINT_HELP, MIN_LONG_SIDE, CommandError
from oetr.data.images import MAX_LONG_SIDE

MAX_PICTURES = 64  # pairs drawn in pairs.png: rows of 244 px, a sheet of at most 15,616 px


def add_box_report(subparsers) -> None:
    p = subparsers.add_parser(
        "box-report",
        help="box accuracy of a checkpoint on held-out shards, against the trivial baselines",
        description="Box-accuracy report of a trained checkpoint on held-out shards, against the trivial baseline.",
    )
    p.add_argument("--checkpoint", required=True, help=CHECKPOINT_HELP)
    p.add_argument(
        "--reference",
        help="a second network to show beside it (at its own long side): a checkpoint, or 'shipped' for the "
        "shipped lite model",
    )
    p.add_argument("--shards", required=True, help="a datagen build folder, or shard URLs/patterns")
    p.add_argument("--split", default="val", help="split of a build folder (default: val)")
    p.add_argument("--out", type=Path, required=True, help="report folder")
    p.add_argument(
        "--long-side",
        type=int,
        metavar="PX",
        help=f"inference long side, {MIN_LONG_SIDE}..{MAX_LONG_SIDE} px (default: the model's)",
    )
    p.add_argument("--max-pairs", type=int, metavar="N", help="at most this many pairs, at least 1 (default: all)")
    p.add_argument(
        "--pictures", type=int, default=8, metavar="N", help=f"pairs drawn in pairs.png, 0..{MAX_PICTURES} (default 8)"
    )
    p.set_defaults(run=run_box_report)


def check_sizes(args) -> None:
    """Refuse ``--long-side``, ``--max-pairs`` and ``--pictures`` out of their bounds, before anything is loaded."""
    if args.long_side is not None and not MIN_LONG_SIDE <= args.long_side <= MAX_LONG_SIDE:
        raise CommandError(f"--long-side must be in {MIN_LONG_SIDE}..{MAX_LONG_SIDE} px, got {args.long_side}")
    if args.max_pairs is not None and args.max_pairs < 1:
        raise CommandError(f"--max-pairs must be at least 1, got {args.max_pairs}")
    if not 0 <= args.pictures <= MAX_PICTURES:
        raise CommandError(f"--pictures must be in 0..{MAX_PICTURES}, got {args.pictures}")


def run_box_report(args) -> int:
    """Write the report into ``--out`` and print its table; bad checkpoints and shards raise (one line)."""
    from oetr.data.shard_specs import resolve_shards
    from oetr.eval.box_report import ESTIMATORS, write_box_report
    from oetr.model import OETR

    check_sizes(args)
    model = OETR.from_checkpoint(args.checkpoint)
    reference = None
    if args.reference is not None:
        reference = OETR.pretrained() if args.reference == "shipped" else OETR.from_checkpoint(args.reference)
    urls = resolve_shards(args.shards, args.split).urls
    description = {"checkpoint": str(args.checkpoint), "shards": args.shards, "split": args.split}
    summary, table = write_box_report(
        model, urls, args.out, description, args.long_side, args.max_pairs, reference, args.reference, args.pictures
    )
    print(table)
    overall = summary["overall"]
    others = ", ".join(f"{overall[w]['iou']:.3f} ({w.replace('_', ' ')})" for w in ESTIMATORS[1:] if w in overall)
    model_iou = overall["model"]["iou"]
    print(f"mean IoU {model_iou:.3f} (model) vs {others} on {overall['pairs']} pairs; report in {args.out}")
    if summary["skipped"]:
        print(f"skipped samples: {', '.join(f'{k} {v}' for k, v in summary['skipped'].items())}")
    return 0
