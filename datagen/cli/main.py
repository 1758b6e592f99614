"""``datagen``: render synthetic scenes, reconstruct photo collections, read and check scene sources, build shards,
show and count them.

    datagen synth --out DIR [--pipeline NAME] [--scenes N] [--views N] [--textures DIR] ... [--workers N]
    datagen reconstruct --photos DIR --out DIR [--pipeline NAME] [--scenes ID..] [SfM settings] [--workers N]
        [--executor local|ray]
    datagen inspect (--source S --root DIR | --pipeline NAME) [--check none|depth|all] [--json F] [--preview PNG]
    datagen build (--source S --root DIR | --pipeline NAME) --out DIR|URL [build settings] [--workers N]
        [--executor local|ray] [--overwrite]
    datagen show OUT [--n 8] [--split S] [--png F]
    datagen stats OUT [--png F] [--no-plot]

Every command prints one clear line and exits with status 2 on bad input or a refused file operation
(disk full, read-only folder, permissions), and 130 when interrupted (143 for SIGTERM, which is handled as
Ctrl-C); details are logged.
"""

from __future__ import annotations

import argparse
import logging
import sys

from datagen import __version__
from datagen.cli.build import add_build
from datagen.cli.inspect_scenes import add_inspect
from datagen.cli.reconstruct import add_reconstruct
from datagen.cli.show import add_show
from datagen.cli.stats import add_stats
from datagen.cli.synth import add_synth
from datagen.errors import BadInputError, ClusterError, UsageError
from oetr.utils.files import os_error_line
from oetr.utils.signals import report_interrupt, sigterm_as_interrupt

RESUME = "finished scenes are kept, run the same command again to resume"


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
            return args.run(args)
    except (BadInputError, UsageError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # disk full, read-only folder, permissions: the system said no, in one line
        print(f"error: {os_error_line(e)}", file=sys.stderr)
        return 2
    except ClusterError as e:
        print(f"error: {e}; {RESUME}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:  # Ctrl-C, or SIGTERM
        return report_interrupt(e, f"error: interrupted; {RESUME}")


if __name__ == "__main__":
    sys.exit(main())
