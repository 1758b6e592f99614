"""MegaDepth, in the layouts people actually have on disk.

* D2-Net / LoFTR: ``Undistorted_SfM/<scene>/{images, sparse}`` (COLMAP, PINHOLE) and depth in
  ``phoenix/S6/zl548/MegaDepth_v1/<scene>/dense*/depths/<stem>.h5``;
* glue-factory: ``Undistorted_SfM/<scene>/images``, ``depth_undistorted/<scene>/<stem>.h5`` and
  ``scene_info/<scene>.npz``;
* scene_info ``.npz`` files alone (image and depth paths relative to the root or to the file).

Geometry comes from the COLMAP model when one is there (it also gives sparse covisibility) and
from the scene_info file otherwise. scene_info files hold *pickled* Python objects, and unpickling
can run arbitrary code: they are read only with ``trust_pickle=True`` (``--trust-pickle``).
LoFTR splits each scene's scene_info into files per overlap range (``0015_0.1_0.3.npz``,
``0015_0.3_0.5.npz``, ...) that list the same images: they are read as one scene, ``0015``, with
each image once, so a scene's pairs are neither duplicated nor weighted by its number of files.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from datagen.colmap_model import find_model_dir, read_model, views_from_model
from datagen.errors import BadInputError, SkipCounter
from datagen.io import image_size
from datagen.megadepth_layout import DEPTH_DIRS, SFM_DIR
from datagen.scene import Scene, View
from datagen.sources.base import require_dir
from oetr.geometry.cameras import Camera, Pose

PICKLE_WARNING = (
    "scene_info .npz files hold pickled Python objects, and loading them can run arbitrary code; "
    "pass --trust-pickle (trust_pickle=True) only for files from a source you trust, or provide the "
    "scene's COLMAP model under Undistorted_SfM/<scene>/sparse instead"
)
LOFTR_RANGE_NAME = re.compile(r"(\d{4})_\d+(?:\.\d+)?_\d+(?:\.\d+)?")


def scene_info_scene(stem: str) -> str:
    """The scene a scene_info file stem names: ``"0015"`` for LoFTR's ``"0015_0.1_0.3"``, else the stem."""
    match = LOFTR_RANGE_NAME.fullmatch(stem)
    return match.group(1) if match else stem


class MegaDepthSource:
    """Scenes of a MegaDepth root.

    Args:
        root: the folder holding ``Undistorted_SfM/``, ``phoenix/`` and/or ``scene_info/``.
        scene_info: a ``.npz`` file or a folder of them (default: ``root/scene_info`` if present).
        trust_pickle: allow loading scene_info files (pickled object arrays).
    """

    name = "megadepth"

    def __init__(self, root: str | Path, scene_info: str | Path | None = None, trust_pickle: bool = False):
        self.root = require_dir(root, "MegaDepth root")
        self.trust_pickle = trust_pickle
        self.scene_info_files: dict[str, list[Path]] = {}  # scene id -> its files, in name order
        info = Path(scene_info) if scene_info is not None else self.root / "scene_info"
        if info.is_file() or info.is_dir():
            for path in [info] if info.is_file() else sorted(info.glob("*.npz")):
                self.scene_info_files.setdefault(scene_info_scene(path.stem), []).append(path.resolve())
        elif scene_info is not None:
            raise BadInputError(info, "scene_info file or folder does not exist", "missing-scene-info")

    def scene_ids(self) -> list[str]:
        sfm = self.root / SFM_DIR
        # Hidden folders are leftovers (e.g. an interrupted `datagen synth`'s `.<scene>.tmp`), not scenes.
        ids = {p.name for p in sfm.iterdir() if p.is_dir() and not p.name.startswith(".")} if sfm.is_dir() else set()
        ids |= set(self.scene_info_files)
        if not ids:
            raise BadInputError(
                self.root, f"no MegaDepth scenes: expected {SFM_DIR}/<scene>/ or scene_info/<scene>.npz", "no-scenes"
            )
        return sorted(ids)

    def load_scene(self, scene_id: str) -> Scene:
        skips = SkipCounter()
        scene_dir = self.root / SFM_DIR / scene_id
        model_dir = find_model_dir(scene_dir) if scene_dir.is_dir() else None
        if model_dir is not None:
            depth_index = self._depth_index(scene_id)

            def depth_for(name: str):
                path = depth_index.get(Path(name).stem)
                return (path, "h5") if path else None

            views, point_ids, xyz = views_from_model(
                read_model(model_dir), model_dir, scene_dir / "images", depth_for, skips
            )
            return Scene(scene_id, self.root, views, self.name, point_ids, xyz, skips)
        if scene_id in self.scene_info_files:
            views: list[View] = []
            seen: set[str] = set()
            for k, path in enumerate(self.scene_info_files[scene_id]):
                views += self._views_from_scene_info(path, skips, seen, first=k == 0)
            return Scene(scene_id, self.root, views, self.name, skipped=skips)
        raise BadInputError(
            scene_dir, f"no COLMAP model in {SFM_DIR}/{scene_id} and no scene_info/{scene_id}.npz", "no-model"
        )

    def _depth_index(self, scene_id: str) -> dict[str, Path]:
        """Image stem -> depth file, over every depth folder of the scene (``dense0`` first)."""
        index: dict[str, Path] = {}
        for pattern in DEPTH_DIRS:
            base = self.root / pattern.format(scene=scene_id)
            folders = sorted(base.glob("dense*/depths")) if "phoenix" in pattern else [base]
            for folder in folders:
                if folder.is_dir():
                    for path in sorted(folder.glob("*.h5")):
                        index.setdefault(path.stem, path)
        return index

    def _views_from_scene_info(self, path: Path, skips: SkipCounter, seen: set[str], first: bool) -> list[View]:
        """The views of one scene_info file, but for images in ``seen`` (read from an earlier file of
        the scene, kept or skipped there); adds the images it reads to ``seen``. Entries without an
        image path are counted in the scene's ``first`` file only: LoFTR's files of a scene list the same
        images, so later files would count the same entries again."""
        if not self.trust_pickle:
            raise BadInputError(path, PICKLE_WARNING, "untrusted-pickle")
        try:
            with np.load(path, allow_pickle=True) as data:
                fields = {k: data[k] for k in ("image_paths", "depth_paths", "intrinsics", "poses")}
                observations = data["points3D_id_to_2D"] if "points3D_id_to_2D" in data.files else None
        except (OSError, ValueError, KeyError) as e:
            raise BadInputError(path, f"not a readable scene_info file ({e})", "bad-scene-info") from e
        arrays = {**fields, **({"points3D_id_to_2D": observations} if observations is not None else {})}
        lengths = {k: len(v) if v.ndim else None for k, v in arrays.items()}
        if None in lengths.values() or len(set(lengths.values())) > 1:
            shown = ", ".join(f"{k} {'scalar' if n is None else n}" for k, n in lengths.items())
            raise BadInputError(path, f"scene_info arrays must be one entry per image ({shown})", "bad-scene-info")
        views = []
        for i, (image, depth, K, pose) in enumerate(zip(*fields.values(), strict=True)):
            if image is None:
                if first:
                    skips.add("no-image-path")  # D2-Net marks images without usable depth this way
                continue
            if str(image) in seen:
                continue
            seen.add(str(image))
            image_path = self._resolve(str(image), path)
            if pose is None or K is None:
                skips.skip(BadInputError(image_path, "no pose or intrinsics in the scene_info file", "no-pose"))
                continue
            if not image_path.is_file():
                skips.skip(BadInputError(image_path, "image file is missing", "missing-image"))
                continue
            try:
                width, height = image_size(image_path)
            except BadInputError as e:  # one undecodable image costs its view, not the scene
                skips.skip(e)
                continue
            depth_path = self._resolve(str(depth), path) if depth is not None else None
            if depth_path is not None and not depth_path.is_file():
                skips.skip(
                    BadInputError(
                        depth_path, "listed depth file is missing (view kept, without depth)", "missing-depth"
                    )
                )
                depth_path = None
            obs = observations[i] if observations is not None else {}
            views.append(
                View(
                    name=Path(str(image)).name,
                    image_path=image_path,
                    camera=Camera(np.asarray(K, dtype=np.float64).reshape(3, 3), width, height),
                    cam_from_world=Pose(np.asarray(pose, dtype=np.float64).reshape(4, 4)),
                    depth_path=depth_path,
                    depth_format="h5",
                    keypoints=np.array(list(obs.values()), dtype=np.float64).reshape(-1, 2),
                    point3D_ids=np.array(list(obs.keys()), dtype=np.int64),
                )
            )
        return views

    def _resolve(self, relative: str, info_file: Path) -> Path:
        """A scene_info path, relative to the root (LoFTR) or to the file's folder (samples)."""
        for base in (self.root, info_file.parent):
            if (base / relative).exists():
                return base / relative
        return self.root / relative
