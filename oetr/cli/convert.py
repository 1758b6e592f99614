"""``oetr convert``: a checkpoint the toolkit reads (the official code's ``oetr.pth``, a Lightning checkpoint) written
in the toolkit's own format, with its config (:meth:`oetr.model.OETR.save_checkpoint`)."""

from __future__ import annotations

from pathlib import Path

from oetr.model import OETR, PRESETS
from oetr.model.checkpoint import CHECKPOINT_FORMAT


def add_convert(subparsers) -> None:
    p = subparsers.add_parser(
        "convert",
        help="write a checkpoint (the official oetr.pth, a Lightning checkpoint) in the toolkit's format",
        description="Read SOURCE as every --checkpoint is read (the official OETR state dict, as its code saves it, "
        "with or without DDP's 'module.' prefix; a Lightning checkpoint; the toolkit's own), check it, and write "
        f"OUT in the toolkit's format ({CHECKPOINT_FORMAT}: its config and weights; the official file's unused "
        "layer4, fc, decoder projections and alias keys dropped). The official weights' terms: academic research "
        "only (the official repository's License.txt).",
    )
    p.add_argument("source", type=Path, metavar="SOURCE", help="the checkpoint to read")
    p.add_argument("out", type=Path, metavar="OUT", help="the checkpoint file to write")
    p.set_defaults(run=run_convert)


def run_convert(args) -> int:
    model = OETR.from_checkpoint(args.source)
    model.save_checkpoint(args.out)
    count = sum(p.numel() for p in model.parameters())
    preset = next((f"the {n!r} network" for n, conf in PRESETS.items() if conf == model.conf), "a network of its own")
    print(f"wrote {args.out}: {preset}, {count:,} parameters")
    return 0
