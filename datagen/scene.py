"""The scene model every source produces and every later stage consumes.

Conventions (the same in the whole package):

* cameras and poses are :mod:`oetr.geometry.cameras`' (COLMAP pixels, ``K`` to those pixels, a view's
  ``cam_from_world`` maps world to camera coordinates; cameras look down +z, y down);
* depth is z-depth in scene units (arbitrary SfM scale), float32, ``0`` = invalid.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from datagen.errors import BadInputError, SkipCounter
from datagen.io import read_colmap_depth, read_depth_h5, read_image
from datagen.point_depth import POINTS, interpolated_depth
from oetr.geometry.cameras import Camera, Pose

DEPTH_READERS = {"h5": read_depth_h5, "colmap": read_colmap_depth}


@dataclass(frozen=True, eq=False)
class View:
    """One calibrated, posed image of a scene.

    Attributes:
        name: image name, unique within the scene (e.g. ``"1234_abcd_o.jpg"``).
        image_path: absolute path of the image file.
        camera: its pinhole camera (no distortion) and image size, pixels as in the module doc.
        cam_from_world: the world-to-camera transform.
        depth_path: dense depth map for this image, or ``None`` (sparse-only scene, or depth from points).
        depth_format: ``"h5"`` (MegaDepth), ``"colmap"`` (``stereo/depth_maps/*.bin``), ``"points"`` (no file:
            interpolated from this view's observed SfM points, :mod:`datagen.point_depth`) or ``None``.
        keypoints: ``(N, 2)`` float64 pixel positions of the sparse 3D points seen in this view.
        point3D_ids: ``(N,)`` int64 ids of those points (keys of ``Scene.point3D_ids``).
        point_depths: ``(N,)`` float64 z-depth of those points in this view's camera (scene units), or ``None``.
    """

    name: str
    image_path: Path
    camera: Camera
    cam_from_world: Pose
    depth_path: Path | None = None
    depth_format: str | None = None
    keypoints: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    point3D_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    point_depths: np.ndarray | None = None

    @property
    def has_depth(self) -> bool:
        return self.depth_path is not None or self.depth_format == POINTS

    def load_image(self) -> np.ndarray:
        """``(H, W, 3)`` uint8 RGB; raises ``BadInputError`` on a bad or wrongly sized file."""
        return read_image(self.image_path, expected_size=self.camera.size)

    def load_depth(self) -> np.ndarray:
        """``(H, W)`` float32 z-depth, 0 = invalid; raises ``BadInputError`` on a bad file."""
        if self.depth_format == POINTS:
            return interpolated_depth(self.keypoints, self.point_depths, self.camera.size)
        if self.depth_path is None:
            raise BadInputError(self.image_path, "this view has no dense depth", "no-depth")
        return DEPTH_READERS[self.depth_format](self.depth_path, expected_hw=(self.camera.height, self.camera.width))


@dataclass(eq=False)
class Scene:
    """A set of views sharing one world frame, as read from one source.

    Attributes:
        id: scene id (e.g. MegaDepth's ``"0015"``).
        root: the source root the scene was read from (record paths are relative to it).
        views: the usable views, in a stable order (sorted by name).
        source: name of the source that produced it (``"megadepth"``, ``"colmap"``, ...).
        point3D_ids: ``(P,)`` int64 ids of the sparse 3D points.
        points3D: ``(P, 3)`` float64 world coordinates of those points.
        skipped: views dropped while reading, counted by reason.

    A scene without any usable view is bad input: constructing one raises ``BadInputError``.
    """

    id: str
    root: Path
    views: list[View]
    source: str
    point3D_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    points3D: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    skipped: SkipCounter = field(default_factory=SkipCounter)

    def __post_init__(self) -> None:
        if not self.views:
            detail = f" (skipped: {self.skipped.as_dict()})" if self.skipped.total else ""
            raise BadInputError(self.root, f"scene {self.id} has no usable view{detail}", "empty-scene")
        self.views = sorted(self.views, key=lambda v: v.name)

    @property
    def has_dense_depth(self) -> bool:
        return any(v.has_depth for v in self.views)

    def view(self, name: str) -> View:
        for v in self.views:
            if v.name == name:
                return v
        raise KeyError(f"scene {self.id} has no view named {name!r}")

    def covisibility(self) -> tuple[np.ndarray, np.ndarray]:
        """Pairs of views that observe common sparse 3D points.

        Returns:
            pairs: ``(M, 2)`` int64 view indices ``i < j`` (into ``self.views``), sorted.
            counts: ``(M,)`` int64 number of distinct 3D points both views observe.
        Cost grows with the observations, not with the square of the views.
        """
        rows = np.concatenate([np.full(len(v.point3D_ids), i) for i, v in enumerate(self.views)])
        ids = np.concatenate([v.point3D_ids for v in self.views]).astype(np.int64)
        if ids.size == 0:
            return np.zeros((0, 2), dtype=np.int64), np.zeros(0, dtype=np.int64)
        _, cols = np.unique(ids, return_inverse=True)
        incidence = sp.csr_matrix((np.ones(ids.size, np.int64), (rows, cols)), shape=(len(self.views), cols.max() + 1))
        incidence.sum_duplicates()
        incidence.data[:] = 1  # a point seen twice in one image still counts once
        shared = sp.triu(incidence @ incidence.T, k=1).tocoo()
        order = np.lexsort((shared.col, shared.row))
        pairs = np.stack([shared.row[order], shared.col[order]], axis=1).astype(np.int64)
        return pairs, shared.data[order].astype(np.int64)

    def validated(self, images: bool = True, depth: bool = True, skips: SkipCounter | None = None) -> Scene:
        """A copy without the views whose image or depth cannot be read; each drop is counted.

        Reads every file, so this is for inspection and small scenes; ``datagen build`` checks
        lazily, per pair. Raises ``BadInputError`` when no view survives.
        """
        skips = skips if skips is not None else SkipCounter()
        kept = []
        for v in self.views:
            try:
                if images:
                    v.load_image()
                if depth and v.has_depth:
                    v.load_depth()
            except BadInputError as e:
                skips.skip(e)
                continue
            kept.append(v)
        counter = SkipCounter()
        counter.update(self.skipped)
        counter.update(skips)
        return replace(self, views=kept, skipped=counter)

    def summary(self) -> dict:
        """Counts that describe the scene, for tables and manifests."""
        pairs, _ = self.covisibility()
        return {
            "scene": self.id,
            "source": self.source,
            "views": len(self.views),
            "with_depth": sum(v.has_depth for v in self.views),
            "points3D": len(self.point3D_ids),
            "covisible_pairs": len(pairs),
            "skipped": self.skipped.as_dict(),
        }


def select_scenes(available: Iterable[str], requested: Iterable[str] | None, where: str | Path) -> list[str]:
    """The requested scene ids in the given order (all available ones, sorted, when ``None``).

    Raises ``BadInputError`` naming ``where`` and the unknown ids.
    """
    available = sorted(available)
    if requested is None:
        return available
    requested = list(requested)
    unknown = [s for s in requested if s not in set(available)]
    if unknown:
        shown = ", ".join(available[:20]) + (" ..." if len(available) > 20 else "")
        raise BadInputError(
            where, f"unknown scene(s) {', '.join(unknown)}; available: {shown or 'none'}", "unknown-scene"
        )
    return requested
