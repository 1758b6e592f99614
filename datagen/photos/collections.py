"""Which scenes a folder of photo collections holds, and where each one's images are.

A *collection* is a folder of photographs of one scene: ``<scene>/images/`` (the layout of
``../shared/data/photo_collections`` and of a COLMAP workspace) or ``<scene>/`` holding the images itself.
The root is a folder of collections, or one collection (a scene named after the folder). Sub-folders of a
scene's image folder are part of it (``oetr pairs`` lists images the same way); hidden files and folders are not.
"""

from __future__ import annotations

import re
from pathlib import Path

from datagen.errors import BadInputError
from oetr.hloc.pair_lists import IMAGE_SUFFIXES

SCENE_ID = re.compile(r"^[A-Za-z0-9_-]+$")  # scene ids become record keys and file names


def _image_folder(folder: Path) -> Path | None:
    """``folder/images`` or ``folder`` when it holds image files directly, else ``None``."""
    if (folder / "images").is_dir():
        return folder / "images"
    has_images = any(p.suffix.lower() in IMAGE_SUFFIXES and p.is_file() for p in folder.iterdir())
    return folder if has_images else None


def find_collections(root: str | Path) -> dict[str, Path]:
    """``{scene id: image folder}`` of the collections under ``root``, sorted by id.

    Raises:
        BadInputError: ``root`` is not a folder, holds no collection, or a scene's name cannot be a scene id.
    """
    root = Path(root)
    if not root.is_dir():
        raise BadInputError(root, "the photo collections folder does not exist", "missing-root")
    own = _image_folder(root)
    if own is not None:
        found = {root.resolve().name: own}
    else:
        found = {}
        for folder in sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")):
            images = _image_folder(folder)
            if images is not None:
                found[folder.name] = images
    if not found:
        raise BadInputError(root, "no photo collection here (<scene>/images/ or <scene>/ with images)", "no-scenes")
    for scene in found:
        if not SCENE_ID.match(scene):
            raise BadInputError(
                root / scene, "a scene name must be letters, digits, '-' and '_' (it names records)", "bad-scene"
            )
    return found
