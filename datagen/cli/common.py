"""What several ``datagen`` subcommands share: the scene source flags (made from :data:`datagen.sources.SOURCES`),
reading them with a ``--pipeline`` entry, and the shards argument's help."""

from __future__ import annotations

import argparse
from pathlib import Path

from datagen.build.pipelines import load_pipeline
from datagen.errors import UsageError
from datagen.scene import select_scenes
from datagen.sources import SOURCES, SourceOption, open_source

# What `show` and `stats` read; a string, not a Path, which would turn s3://bucket into s3:/bucket.
SHARDS_HELP = "a build folder, local or a URL (s3://bucket/prefix), or shard files, a glob or a URL of them"


def add_pipeline_arguments(parser: argparse.ArgumentParser, what: str = "source, root and options") -> None:
    """``--pipeline NAME`` and ``--pipelines FILE``."""
    parser.add_argument("--pipeline", help=f"take {what} from this pipelines.yaml entry")
    parser.add_argument("--pipelines", type=Path, help="pipelines file (default: ./pipelines.yaml)")


def source_options() -> dict[str, tuple[SourceOption, list[str]]]:
    """``{option name: (its first declaration, the sources that take it)}`` over :data:`SOURCES`, in order."""
    options: dict[str, tuple[SourceOption, list[str]]] = {}
    for source, entry in SOURCES.items():
        for option in entry.options:
            options.setdefault(option.name, (option, []))[1].append(source)
    return options


def add_source_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags that pick a source and its scenes (shared by every command that reads scenes): ``--source`` with
    the choices of :data:`SOURCES`, and a flag per source option, its help naming the sources that take it."""
    g = parser.add_argument_group("scene source")
    add_pipeline_arguments(g)
    roots = "; ".join(f"{name}: {entry.root}" for name, entry in SOURCES.items())
    g.add_argument("--source", choices=list(SOURCES), help="input layout")
    g.add_argument("--root", type=Path, help=f"dataset root ({roots})")
    g.add_argument("--scenes", nargs="+", metavar="ID", help="only these scenes (default: all found)")
    for name, (option, sources) in source_options().items():
        g.add_argument(
            f"--{name.replace('_', '-')}", dest=name, help=f"{', '.join(sources)}: {option.help}", **option.argparse
        )


def source_settings(args: argparse.Namespace) -> tuple[str, str, dict, dict]:
    """``(source, root, source options, pipeline settings)`` from the flags and ``--pipeline``
    (flags win). A pipeline's section named by the source's ``pipeline_section`` (a synthetic pipeline's
    ``synth``) adds to its options."""
    settings: dict = load_pipeline(args.pipeline, args.pipelines) if args.pipeline else {}
    name = args.source or settings.get("source")
    root = args.root or settings.get("root")
    if name is None or root is None:
        raise UsageError("give --source and --root, or --pipeline NAME")
    if name not in SOURCES:  # a pipeline's `source:`; the flag's choices are checked by argparse
        raise UsageError(f"unknown source {name!r}; choose one of {', '.join(SOURCES)}")
    entry = SOURCES[name]
    options = dict(settings.get("options") or {})
    if entry.pipeline_section:
        options.update(settings.get(entry.pipeline_section) or {})
    for option in entry.options:
        value = getattr(args, option.name)
        if value is not None:
            options[option.name] = str(value) if isinstance(value, Path) else value
    return name, str(root), options, settings


def source_from_arguments(args: argparse.Namespace):
    """The source named by the flags, and the selected scene ids."""
    name, root, options, _ = source_settings(args)
    source = open_source(name, root, **options)
    return source, select_scenes(source.scene_ids(), args.scenes, source.root)
