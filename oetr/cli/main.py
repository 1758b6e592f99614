"""The ``oetr`` command line.

    oetr predict [--checkpoint C] IMG0 IMG1 [--out vis.png] [--color R,G,B] [--long-side N] [--device D]
    oetr pairs --images DIR --out pairs.txt (--exhaustive | --sequential N | --retrieval N
        | --covisibility N --model DIR
        | --overlap-score N [--candidates K] [--checkpoint C]) [--long-side PX] [--device D]
    oetr match --images DIR --pairs FILE --out DIR [--overlap model|matches|none] [--checkpoint C]
        [--matcher sift] [--max-keypoints N] [--long-side N|native] [--box-margin F] [--merge-radius PX]
        [--matches-matcher sift] [--matches-long-side PX] [--model-threads N] [--min-matches N] [--device D] [-q]
    oetr reconstruct --images DIR --matches DIR --out DIR [--pairs FILE]
        [--camera-mode auto|per_image|per_folder|single] [--camera-model M] [--min-model-size N] [--mapping-trials N]
        [--threads N] [--seed N] [-v]
    oetr evaluate (--shards SPEC [--split val] | --pairs FILE --images DIR) --out DIR
        [--overlap none,gt,model,matches] [--checkpoint C] [--matcher sift] [--max-keypoints N] [--long-side N|native]
        [--matches-matcher sift] [--matches-long-side PX] [--box-margin F] [--model-threads N]
        [--estimator ransac,magsac,poselib] [--ransac-threshold PX] [--sweep PX,PX,..] [--min-matches N]
        [--max-pairs N] [--match-pictures N] [--cache DIR] [--overwrite] [--device D] [-q]
    oetr box-report --checkpoint C --shards SPEC [--split val] --out DIR [--reference C|shipped] [--long-side N]
        [--max-pairs N] [--pictures N]
    oetr convert SOURCE OUT   # e.g. the official oetr.pth -> the toolkit's checkpoint format

Each subcommand is a module of this folder (:mod:`oetr.cli.predict`, :mod:`oetr.cli.pairs`, :mod:`oetr.cli.match`,
:mod:`oetr.cli.reconstruct`, :mod:`oetr.cli.evaluate`, :mod:`oetr.cli.box_report`, :mod:`oetr.cli.convert`)
whose ``add_<name>(subparsers)`` registers its arguments and its ``run(args) -> int``. A problem with the inputs
ends in one line ``error: ...`` on stderr and exit status 2; Ctrl-C in ``error: interrupted`` and status 130,
SIGTERM alike (status 143).
"""

from __future__ import annotations

import argparse
import sys

from oetr.cli.box_report import add_box_report
from oetr.cli.common import CommandError
from oetr.cli.convert import add_convert
from oetr.cli.evaluate import add_evaluate
from oetr.cli.match import add_match
from oetr.cli.pairs import add_pairs
from oetr.cli.predict import add_predict
from oetr.cli.reconstruct import add_reconstruct
from oetr.model.checkpoint import CheckpointError
from oetr.utils.files import os_error_line
from oetr.utils.signals import report_interrupt, sigterm_as_interrupt


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="oetr", description="Overlap estimation (OETR) to guide feature matching.")
    subparsers = parser.add_subparsers(dest="command", required=True)
    add_predict(subparsers)
    add_evaluate(subparsers)
    add_pairs(subparsers)
    add_match(subparsers)
    add_reconstruct(subparsers)
    add_box_report(subparsers)
    add_convert(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        with sigterm_as_interrupt():
            return args.run(args)
    except (CommandError, CheckpointError, ValueError) as e:  # ValueError: inputs a command cannot use
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a full disk, a read-only folder: naming the file
        print(f"error: {os_error_line(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:  # Ctrl-C, or SIGTERM
        return report_interrupt(e, "error: interrupted")


if __name__ == "__main__":
    sys.exit(main())
