"""Synthetic scenes: what ``datagen synth`` writes (:mod:`datagen.synth.generate`), read back as MegaDepth."""

from __future__ import annotations

from pathlib import Path

from datagen.errors import BadInputError
from datagen.scene import Scene
from datagen.sources.megadepth import MegaDepthSource
from datagen.synth.generate import MARKER, SynthSettings, write_synthetic


class SyntheticSource(MegaDepthSource):
    """Synthetic scenes under ``root``, rendered there first unless already there.

    Reads exactly like :class:`MegaDepthSource` (that is the point). The options are those of
    :class:`SynthSettings`; with none, an existing dataset is read whatever its configuration.
    """

    name = "synthetic"

    def __init__(self, root: str | Path, progress: bool = False, **config):
        root = Path(root)
        if config or not (root / MARKER).is_file():
            try:
                settings = SynthSettings(**config)
            except (TypeError, ValueError) as e:  # the options of a pipeline or of open_source's caller
                raise BadInputError(root, f"synthetic scene settings: {e}", "config") from e
            root.mkdir(parents=True, exist_ok=True)
            write_synthetic(root, settings, progress=progress)
        super().__init__(root)

    def load_scene(self, scene_id: str) -> Scene:
        scene = super().load_scene(scene_id)
        scene.source = self.name
        return scene
