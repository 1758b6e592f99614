"""The ``oetr`` command: one module per subcommand, each ``add_<name>(subparsers)`` and its ``run(args)``.

:mod:`.main` (the parser, the console script ``oetr``), :mod:`.common` (the one-line user error, the network
loader, the shared options), :mod:`.predict`, :mod:`.pairs`, :mod:`.match`, :mod:`.reconstruct`,
:mod:`.evaluate`, :mod:`.box_report`. A subcommand loads what only it needs when it runs (``oetr match`` does
not load the evaluation's shard reading, runner or report).

May import: any folder of ``oetr`` (the highest); nothing imports it.
"""
