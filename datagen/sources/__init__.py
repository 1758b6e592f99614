"""Scene sources: one module per input layout, each turning a folder into ``Scene`` objects.

Every source has ``name``, ``root``, ``scene_ids()`` and ``load_scene(scene_id) -> Scene``;
:func:`open_source` builds one by name; :func:`load_scenes` (with the protocol, in :mod:`datagen.sources.base`)
reads several, counting bad scenes instead of stopping at the first.

May import: the top-level modules of ``datagen``, :mod:`datagen.synth` (``synthetic`` reads what
:mod:`datagen.synth.generate` writes), :mod:`datagen.workers`; :mod:`oetr.geometry`.
"""

from __future__ import annotations

from pathlib import Path

from datagen.sources.base import Source, load_scenes, require_dir

__all__ = ["Source", "load_scenes", "open_source", "require_dir"]


def open_source(name: str, root: str | Path, **options) -> Source:
    """A source by name (``megadepth``, ``colmap``, ``synthetic``); options go to its constructor."""
    from datagen.sources.colmap import ColmapSource
    from datagen.sources.megadepth import MegaDepthSource
    from datagen.sources.synthetic import SyntheticSource

    sources = {"megadepth": MegaDepthSource, "colmap": ColmapSource, "synthetic": SyntheticSource}
    if name not in sources:
        raise ValueError(f"unknown source {name!r}; choose one of {', '.join(sources)}")
    return sources[name](root, **options)
