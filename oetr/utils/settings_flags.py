"""Settings dataclasses whose fields are also command-line flags: each setting defined once, with its default
and its help, and the flags of ``oetr`` and ``datagen`` generated from them.

A field made by :func:`setting` is a flag ``--[PREFIX-]NAME`` (``_`` written ``-``) unless its metadata names
another; fields made otherwise are not flags. :func:`add_setting_flags` adds a settings class's flags to a
parser, :func:`flag_values` reads them back as constructor keywords.
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import field

# The --help sections of oetr's matching commands (evaluate, match), each shared by several settings classes.
MATCHING, GUIDANCE, POSES = "matching", "overlap guidance", "pose estimation"


def setting(default, help: str, group: str | None = None, flag: str | None = None, **argparse_options):
    """A dataclass field that is also a flag.

    Args:
        default: the field's default (and the flag's, unless the parser leaves flags unset).
        help: the flag's help; ``(default ...)`` is appended unless it already says what the default is.
        group: the ``--help`` section it is listed in (``None``: the parser's own options).
        flag: the flag's name without ``--`` and prefix, when it is not the field's name (``--estimator``
            for ``estimators``).
        argparse_options: the rest of ``add_argument``'s keywords (``type``, ``choices``, ``metavar``, ...).
    """
    metadata = {"help": help, "group": group, "flag": flag, "argparse": argparse_options}
    return field(default=default, metadata=metadata)


def setting_flags(settings: type) -> list[dataclasses.Field]:
    """The fields of the settings dataclass ``settings`` that are flags, in definition order (a subclass's
    redefinition of a field in its parent's place)."""
    return [f for f in dataclasses.fields(settings) if "argparse" in f.metadata]


def _dest(f: dataclasses.Field, prefix: str) -> str:
    return f"{prefix}_{f.name}" if prefix else f.name


def _default_text(value) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, (list, tuple)):
        return " ".join(map(str, value))
    return str(value)


def add_setting_flags(
    parser: argparse.ArgumentParser, settings: type, *, prefix: str = "", unset: bool = False
) -> None:
    """One flag per :func:`setting_flags` field of ``settings``.

    Args:
        prefix: put before every flag's name and ``dest`` (``"matches"``: ``--matches-long-side``).
        unset: flags default to ``None`` (unset: a pipeline's value or the field's default applies, as
            ``datagen build`` reads them), not to the field's default.
    """
    for f in setting_flags(settings):
        group = f.metadata["group"]
        target = parser if group is None else argument_group(parser, group)
        help_text = f.metadata["help"]
        if "default" not in help_text:
            help_text += f" (default {_default_text(f.default)})"
        name = "-".join(filter(None, (prefix, f.metadata["flag"] or f.name))).replace("_", "-")
        default = None if unset else f.default
        target.add_argument(
            f"--{name}", dest=_dest(f, prefix), default=default, help=help_text, **f.metadata["argparse"]
        )


def argument_group(parser: argparse.ArgumentParser, title: str) -> argparse._ArgumentGroup:
    """The parser's argument group ``title``, made if it has none (so that two settings classes share one)."""
    for group in parser._action_groups:
        if group.title == title:
            return group
    return parser.add_argument_group(title)


def flag_values(args: argparse.Namespace, settings: type, *, prefix: str = "", unset: bool = False) -> dict:
    """``{field name: value}`` of the flags of ``settings`` in ``args``; with ``unset`` (flags added with
    ``unset``), only those given (not ``None``)."""
    values = {f.name: getattr(args, _dest(f, prefix)) for f in setting_flags(settings)}
    return {name: value for name, value in values.items() if not unset or value is not None}


def pixels_or_native(text: str) -> int | None:
    """A ``--long-side`` value: a number of pixels, or ``native`` (``None``: the images' own size)."""
    if text == "native":
        return None
    if not text.isdigit():
        raise argparse.ArgumentTypeError(f"expected a number of pixels or 'native', got {text!r}")
    return int(text)


def comma_separated(choices, what: str):
    """An argparse type: comma-separated names of ``choices`` (``what`` names them in the error), each once,
    in the order given."""

    def parse(text: str) -> tuple[str, ...]:
        names = [m.strip() for m in text.split(",") if m.strip()]
        if not names or any(n not in choices for n in names):
            raise argparse.ArgumentTypeError(f"expected {what} of {', '.join(choices)} (comma-separated), got {text!r}")
        return tuple(dict.fromkeys(names))

    return parse


def comma_numbers(text: str) -> tuple[float, ...]:
    """An argparse type: comma-separated pixel thresholds."""
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        values = []
    if not values:
        raise argparse.ArgumentTypeError(f"expected pixel thresholds (comma-separated numbers), got {text!r}")
    return tuple(values)
