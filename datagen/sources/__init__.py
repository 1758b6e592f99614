"""Scene sources: one module per input layout, each turning a folder into ``Scene`` objects.

Every source has ``name``, ``root``, ``scene_ids()`` and ``load_scene(scene_id) -> Scene``;
:func:`open_source` builds one by name, :func:`load_scenes` reads several, counting bad scenes
instead of stopping at the first.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Protocol

from datagen.errors import BadInputError, SkipCounter
from datagen.scene import Scene


class Source(Protocol):
    name: str
    root: Path

    def scene_ids(self) -> list[str]: ...

    def load_scene(self, scene_id: str) -> Scene: ...


def open_source(name: str, root: str | Path, **options) -> Source:
    """A source by name (``megadepth``, ``colmap``, ``synthetic``); options go to its constructor."""
    from datagen.sources.colmap import ColmapSource
    from datagen.sources.megadepth import MegaDepthSource
    from datagen.sources.synthetic import SyntheticSource

    sources = {"megadepth": MegaDepthSource, "colmap": ColmapSource, "synthetic": SyntheticSource}
    if name not in sources:
        raise ValueError(f"unknown source {name!r}; choose one of {', '.join(sources)}")
    return sources[name](root, **options)


def load_scenes(source: Source, scene_ids: list[str], skips: SkipCounter) -> Iterator[Scene]:
    """Yield the scenes that load; a scene that is bad input is logged and counted in ``skips``."""
    for scene_id in scene_ids:
        try:
            yield source.load_scene(scene_id)
        except BadInputError as e:
            skips.skip(e)


def require_dir(path: str | Path, what: str) -> Path:
    """``path`` as a resolved ``Path``; a missing folder raises ``BadInputError``."""
    path = Path(path).expanduser()
    if not path.is_dir():
        raise BadInputError(path, f"{what} does not exist or is not a folder", "missing-root")
    return path.resolve()
