"""The shard sample of a chosen pair: its stored images and depth maps, and its pair record."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from datagen.build.shards import npy_bytes
from datagen.cache import ByteLRU
from datagen.config import BuildSettings
from datagen.errors import BadInputError
from datagen.scene import Scene
from datagen.timing import StageTimer
from datagen.training_pairs.overlap import PairScorer
from datagen.training_pairs.selection import ScoredPair
from oetr.data.record_checks import DEPTH_GT_KINDS
from oetr.data.records import DEPTH_FIELDS, IMAGE_FIELDS, PairRecord
from oetr.geometry.boxes import scale_ratio
from oetr.geometry.cameras import PairGeometry

FLOAT16_HEADROOM = 32768.0  # stored depth stays below this (float16 max is 65504)


class StoredViews:
    """The images and depth maps of a scene's views as they go into the shards, encoded once each.

    Images are resized to ``max_size`` (long side, aspect kept, never upscaled) and JPEG-encoded
    with cv2; depth maps are reduced to ``depth_size`` by nearest sampling and stored as float16.
    """

    def __init__(self, scene: Scene, config: BuildSettings, timer: StageTimer, cache_bytes: int = 1 << 29):
        self.scene, self.config, self.timer = scene, config, timer
        self._images: ByteLRU[bytes] = ByteLRU(cache_bytes, size_of=len)  # view index -> JPEG bytes
        self._bad: dict[int, BadInputError] = {}

    def stored_size(self, i: int) -> tuple[int, int]:
        w, h = self.scene.views[i].camera.size
        s = min(1.0, self.config.max_size / max(w, h)) if self.config.max_size else 1.0
        return max(1, round(w * s)), max(1, round(h * s))

    def image(self, i: int) -> bytes:
        if i in self._bad:
            raise self._bad[i]
        cached = self._images.get(i)
        if cached is not None:
            return cached
        try:
            with self.timer("read_images"):
                rgb = self.scene.views[i].load_image()
        except BadInputError as e:
            self._bad[i] = e
            raise
        with self.timer("encode_images"):
            size = self.stored_size(i)
            if size != (rgb.shape[1], rgb.shape[0]):
                rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
            ok, data = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, self.config.jpeg_quality])
        if not ok:
            raise BadInputError(self.scene.views[i].image_path, "cannot encode the image as JPEG", "encode-failed")
        encoded = data.tobytes()
        self._images.put(i, encoded)
        return encoded

    def depth(self, i: int, depth: np.ndarray) -> tuple[bytes, list[int], float]:
        """Reduced float16 depth (npy bytes), its ``[Wd, Hd]`` and its unit (see ``schema``)."""
        with self.timer("encode_depth"):
            h, w = depth.shape
            s = min(1.0, self.config.depth_size / max(w, h))
            wd, hd = max(1, round(w * s)), max(1, round(h * s))
            # Nearest sampling (never averaging across depth edges): reduced pixel centre -> source pixel.
            cols = np.minimum(((np.arange(wd) + 0.5) * w / wd).astype(np.int64), w - 1)
            rows = np.minimum(((np.arange(hd) + 0.5) * h / hd).astype(np.int64), h - 1)
            reduced = depth[np.ix_(rows, cols)]
            peak = float(reduced.max()) if reduced.size else 1.0
            unit = 2.0 ** math.ceil(math.log2(peak / FLOAT16_HEADROOM)) if peak > 0 else 1.0
            return npy_bytes((reduced / unit).astype(np.float16)), [wd, hd], unit


def key_prefix(scene_id: str) -> str:
    """The scene's part of its sample keys: webdataset splits a sample's file names at the first dot."""
    return scene_id.replace(".", "_")


def sample_key(scene_id: str, i: int, j: int) -> str:
    """``<scene>__<i>__<j>`` with view indices, dots replaced."""
    return f"{key_prefix(scene_id)}__{i}__{j}"


def _record_path(path: Path, root: Path) -> str:
    """``path`` relative to ``root`` when it lies under it, else absolute (e.g. ``--image-dir /abs``)."""
    return path.relative_to(root).as_posix() if path.is_relative_to(root) else path.as_posix()


def _round(values, digits: int = 4) -> list:
    return [round(float(v), digits) for v in values]


def pair_sample(
    scene: Scene, stored: StoredViews, scorer: PairScorer | None, config: BuildSettings, split: str, pair: ScoredPair
) -> tuple[PairRecord, dict[str, bytes]]:
    """The record and shard files of a chosen pair (``scorer``: its depth maps, ``None`` for sparse
    ground truth); raises ``BadInputError`` for a bad image."""
    i, j, overlap = pair.i, pair.j, pair.overlap
    v0, v1 = scene.views[i], scene.views[j]
    files = {IMAGE_FIELDS[0]: stored.image(i), IMAGE_FIELDS[1]: stored.image(j)}
    camera0, camera1 = v0.camera.resized(*stored.stored_size(i)), v1.camera.resized(*stored.stored_size(j))
    geometry = PairGeometry.from_views(camera0, v0.cam_from_world, camera1, v1.cam_from_world)
    s0 = np.array([camera0.width / v0.camera.width, camera0.height / v0.camera.height] * 2)
    s1 = np.array([camera1.width / v1.camera.width, camera1.height / v1.camera.height] * 2)
    box0, box1 = overlap.box0 * s0, overlap.box1 * s1
    depth_fields: dict = {}
    if scorer is not None:
        d0, size_d0, unit0 = stored.depth(i, scorer.depth(i))
        d1, size_d1, unit1 = stored.depth(j, scorer.depth(j))
        files[DEPTH_FIELDS[0]], files[DEPTH_FIELDS[1]] = d0, d1
        depth_fields = {"depth_size0": size_d0, "depth_size1": size_d1, "depth_unit0": unit0, "depth_unit1": unit1}
    record = PairRecord(
        key=sample_key(scene.id, i, j),
        scene=scene.id,
        split=split,
        image0=_record_path(v0.image_path, scene.root),
        image1=_record_path(v1.image_path, scene.root),
        size0=list(camera0.size),
        size1=list(camera1.size),
        K0=camera0.K.tolist(),
        K1=camera1.K.tolist(),
        T_0to1=geometry.T_0to1.matrix.tolist(),
        box0=_round(box0),
        box1=_round(box1),
        overlap0=round(overlap.overlap0, 4),
        overlap1=round(overlap.overlap1, 4),
        overlap=round(overlap.overlap, 4),
        scale_ratio=round(float(scale_ratio(box0, box1)), 4),
        gt=overlap.gt,
        covisible_points=int(pair.covisible),
        source_size0=list(v0.camera.size),
        source_size1=list(v1.camera.size),
        depth_tolerance=config.depth_tolerance if overlap.gt in DEPTH_GT_KINDS else None,
        stride=max(scorer.stride_of(i), scorer.stride_of(j)) if scorer is not None else None,
        **depth_fields,
    )
    return record, files
