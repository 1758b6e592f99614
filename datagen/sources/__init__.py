"""Scene sources: one module per input layout, each turning a folder into ``Scene`` objects, and one registry.

Every source has ``name``, ``root``, ``scene_ids()`` and ``load_scene(scene_id) -> Scene``. :data:`SOURCES` holds
one :class:`SourceEntry` per source: how to make it, its constructor options (the ``datagen`` CLI makes a flag of
each), its split defaults and the pipelines.yaml section that holds options too. A new source is its module and
one entry here; :func:`open_source` builds one by name; :func:`load_scenes` (with the protocol, in
:mod:`datagen.sources.base`) reads several, counting bad scenes instead of stopping at the first.

May import: the top-level modules of ``datagen``, :mod:`datagen.synth` (``synthetic`` reads what
:mod:`datagen.synth.generate` writes), :mod:`datagen.workers`; :mod:`oetr.geometry`.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from datagen.sources.base import Source, load_scenes, require_dir

__all__ = [
    "SOURCES", "Source", "SourceEntry", "SourceOption", "load_scenes", "open_source", "require_dir", "source_entry",
]  # fmt: skip

MEGADEPTH_VAL = ("0015", "0022")  # MegaDepth-1500's scenes: validation, never training


@dataclass(frozen=True)
class SourceOption:
    """A constructor option of a source that is also a ``datagen`` flag, ``--<name with dashes>``.

    Attributes:
        name: the constructor's keyword (and the flag's ``dest``).
        help: the flag's help; the CLI prefixes the names of the sources that take it.
        argparse: further ``add_argument`` options (``type``, ``choices``, ``action``); a ``Path`` value reaches
            the constructor as a string, as a pipeline's would.
    """

    name: str
    help: str
    argparse: dict = field(default_factory=dict)


def no_val_scenes(scene_ids: list[str]) -> list[str]:
    """No validation scene unless asked for (``--val-scenes``)."""
    return []


@dataclass(frozen=True)
class SourceEntry:
    """One source of :data:`SOURCES`.

    Attributes:
        factory: the source class, or ``"module:Class"`` imported on first use (a source's reading stack is
            loaded only when it is read).
        root: what ``--root`` is for it.
        options: its constructor options that are flags.
        exclusion: the scene list kept out of every split by default
            (``datagen.training_pairs.splits.EXCLUSION_LISTS``).
        val_scenes: ``scene ids -> validation scenes`` by default.
        pipeline_section: a pipelines.yaml section whose settings are constructor options too (``synth``: a
            synthetic source renders its scenes with them), or ``None``.
    """

    factory: type | str
    root: str
    options: tuple[SourceOption, ...] = ()
    exclusion: str = "none"
    val_scenes: Callable[[list[str]], list[str]] = no_val_scenes
    pipeline_section: str | None = None

    def make(self, root: str | Path, **options) -> Source:
        factory = self.factory
        if isinstance(factory, str):
            module, name = factory.split(":")
            factory = getattr(importlib.import_module(module), name)
        return factory(root, **options)


def last_scene(scene_ids: list[str]) -> list[str]:
    """The last scene in name order, when there are two or more (one scene is all training)."""
    return [sorted(scene_ids)[-1]] if len(scene_ids) >= 2 else []


SOURCES: dict[str, SourceEntry] = {
    "megadepth": SourceEntry(
        "datagen.sources.megadepth:MegaDepthSource",
        "MegaDepth root",
        (
            SourceOption(
                "trust_pickle",
                "allow reading scene_info .npz files (pickled objects; trusted files only)",
                {"action": "store_true", "default": None},
            ),
            SourceOption("scene_info", "a scene_info .npz file or folder of them", {"type": Path}),
        ),
        exclusion="imc2021",
        val_scenes=lambda scene_ids: list(MEGADEPTH_VAL),
    ),
    "colmap": SourceEntry(
        "datagen.sources.colmap:ColmapSource",
        "COLMAP workspace, or a folder of them",
        (
            SourceOption("model_dir", "model folder, if not sparse/, sparse/0/, ...", {"type": Path}),
            SourceOption("image_dir", "image folder (default: images)", {"type": Path}),
            SourceOption(
                "depth",
                "which dense depth maps (points: interpolated from each view's SfM points)",
                {"choices": ["geometric", "photometric", "points", "none"]},
            ),
            SourceOption(
                "undistort_to",
                "undistort workspaces with distorted cameras into this folder and read those",
                {"type": Path},
            ),
        ),
    ),
    "synthetic": SourceEntry(
        "datagen.sources.synthetic:SyntheticSource",
        "synthetic folder (datagen synth's)",
        val_scenes=last_scene,
        pipeline_section="synth",
    ),
}


def source_entry(name: str) -> SourceEntry:
    """The entry of a source name; ``ValueError`` names the known ones."""
    if name not in SOURCES:
        raise ValueError(f"unknown source {name!r}; choose one of {', '.join(SOURCES)}")
    return SOURCES[name]


def open_source(name: str, root: str | Path, **options) -> Source:
    """A source of :data:`SOURCES` by name; options go to its constructor."""
    return source_entry(name).make(root, **options)
