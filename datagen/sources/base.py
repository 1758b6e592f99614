"""What every source is and shares: the :class:`Source` protocol, reading several scenes, the root check.

Each source module (``megadepth``, ``colmap``, ``synthetic``) imports this one; the package's
:func:`~datagen.sources.open_source` imports the source modules, so none of them imports the package.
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
