"""The ``oetr`` command and its subcommands."""
