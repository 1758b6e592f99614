"""The ``datagen`` command: one module per subcommand, each ``add_<name>(subparsers)`` and its ``run``, as
:mod:`oetr.cli` spells them.

:mod:`.main` (the parser, the console script ``datagen``), :mod:`.common` (the scene source flags, made from
:data:`datagen.sources.SOURCES`, and ``--pipeline``), :mod:`.synth`, :mod:`.inspect_scenes` (``datagen inspect``),
:mod:`.build`, :mod:`.reconstruct`, :mod:`.show`, :mod:`.stats`. A subcommand loads what only it needs when it runs.

May import: any folder of ``datagen`` (the highest); nothing imports it.
"""
