"""Any COLMAP workspace: a sparse model (binary or text), its images, and dense depth if present.

A workspace is a folder with ``images/`` and a model in ``sparse/``, ``sparse/0/``, ``sparse-txt/``,
``reconstruction/`` or the folder itself; dense depth is read from
``stereo/depth_maps/<image name>.geometric.bin`` (or ``.photometric.bin``), as written by
``colmap patch_match_stereo``, or interpolated from each view's observed SfM points (``depth="points"``,
:mod:`datagen.point_depth`: for workspaces without dense depth, such as ``datagen reconstruct``'s). Without depth
the scene is sparse-only.

The root is either one workspace (one scene, named after the folder) or a folder of workspaces.
Distorted cameras are refused unless ``undistort_to`` is given, in which case the workspace is
undistorted there once (pycolmap's image undistorter) and that copy is read.
"""

from __future__ import annotations

from pathlib import Path

from datagen.colmap_model import (
    find_model_dir,
    has_distortion,
    is_model_dir,
    read_model,
    undistort_workspace,
    views_from_model,
)
from datagen.errors import BadInputError, SkipCounter
from datagen.point_depth import POINTS
from datagen.scene import Scene
from datagen.sources.base import require_dir

DEPTH_KINDS = ("geometric", "photometric")


class ColmapSource:
    """Scenes from COLMAP workspaces.

    Args:
        root: a workspace, or a folder whose sub-folders are workspaces.
        model_dir: model folder (absolute, or relative to each workspace) when not a default one.
        image_dir: image folder (absolute, or relative to each workspace); default ``images``.
        depth: ``"geometric"`` (default, falls back to photometric), ``"photometric"``, ``"points"`` (interpolated
            from the SfM points, for every view) or ``"none"``.
        undistort_to: folder for undistorted copies of workspaces with distorted cameras.
    """

    name = "colmap"

    def __init__(
        self,
        root: str | Path,
        model_dir: str | Path | None = None,
        image_dir: str | Path = "images",
        depth: str = "geometric",
        undistort_to: str | Path | None = None,
    ):
        self.root = require_dir(root, "COLMAP workspace")
        if depth not in (*DEPTH_KINDS, POINTS, "none"):
            raise ValueError(f"depth must be one of {', '.join(DEPTH_KINDS)}, {POINTS}, none; got {depth!r}")
        self.model_dir = Path(model_dir) if model_dir is not None else None
        self.image_dir = Path(image_dir)
        self.depth = depth
        self.undistort_to = Path(undistort_to) if undistort_to is not None else None
        self.single = self._model_of(self.root) is not None

    def _model_of(self, workspace: Path) -> Path | None:
        if self.model_dir is not None:
            model_dir = (workspace / self.model_dir).resolve()  # an absolute model_dir wins the join
            return model_dir if is_model_dir(model_dir) else None
        return find_model_dir(workspace)

    def scene_ids(self) -> list[str]:
        if self.single:
            return [self.root.name]
        ids = sorted(p.name for p in self.root.iterdir() if p.is_dir() and self._model_of(p) is not None)
        if not ids:
            raise BadInputError(
                self.root, "no COLMAP model here or in any sub-folder (sparse/, sparse/0/, ...)", "no-scenes"
            )
        return ids

    def load_scene(self, scene_id: str) -> Scene:
        workspace = self.root if self.single and scene_id == self.root.name else self.root / scene_id
        model_dir = self._model_of(workspace)
        if model_dir is None:
            raise BadInputError(
                workspace, "no COLMAP model (sparse/, sparse/0/, sparse-txt/, reconstruction/)", "no-model"
            )
        image_dir = workspace / self.image_dir
        if not image_dir.is_dir():
            raise BadInputError(
                image_dir, "image folder does not exist (set image_dir / --image-dir)", "missing-images"
            )
        rec = read_model(model_dir)
        if has_distortion(rec) and self.undistort_to is not None:
            workspace = undistort_workspace(model_dir, image_dir, self.undistort_to / scene_id)
            model_dir, image_dir = find_model_dir(workspace), workspace / "images"
            rec = read_model(model_dir)
        skips = SkipCounter()
        views, point_ids, xyz = views_from_model(rec, model_dir, image_dir, self._depth_lookup(workspace), skips)
        # The source root, not the workspace: in a folder of workspaces, record paths then name theirs.
        return Scene(scene_id, self.root, views, self.name, point_ids, xyz, skips)

    def _depth_lookup(self, workspace: Path):
        if self.depth == POINTS:
            return lambda name: (None, POINTS)
        kinds = () if self.depth == "none" else (self.depth, *(k for k in DEPTH_KINDS if k != self.depth))
        depth_dir = workspace / "stereo" / "depth_maps"

        def depth_for(name: str):
            for kind in kinds:
                path = depth_dir / f"{name}.{kind}.bin"
                if path.is_file():
                    return path, "colmap"
            return None

        return depth_for
