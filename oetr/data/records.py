"""The pair record and the shard sample layout: the contract between datagen, training and evaluation.

A **pair record** is one JSON object: a line of ``OUT/pairs.jsonl`` and the ``meta.json`` of the
shard sample with the same ``key``. A **shard sample** holds::

    <key>.image0.jpg   <key>.image1.jpg     the images as stored (RGB JPEG, maybe resized)
    <key>.meta.json                          the pair record
    <key>.depth0.npy   <key>.depth1.npy     z-depth at reduced resolution, float16, 0 = invalid
                                            (absent when the record's ``gt`` is ``"sparse"``)

Conventions: pixels as COLMAP (``(0, 0)`` = top-left corner of the top-left pixel), boxes xyxy in
stored-image pixels, ``K0``/``K1`` for the stored images, ``T_0to1`` maps camera-0 coordinates to
camera-1 coordinates (scene units). A stored depth map of size ``(Wd, Hd)`` for an image of size
``(W, H)`` has intrinsics ``diag(Wd / W, Hd / H, 1) @ K``; multiply its values by ``depth_unit0``
(``depth_unit1``) to get scene units (a power of two that keeps float16 in range). Its pixel
``(xd, yd)`` holds the depth of the source pixel nearest to its centre.
"""

from __future__ import annotations

import json
from dataclasses import MISSING, asdict, dataclass, field, fields

import numpy as np

from oetr.data.record_checks import check_record
from oetr.geometry.cameras import Camera, PairGeometry, Pose

IMAGE_FIELDS = ("image0.jpg", "image1.jpg")
DEPTH_FIELDS = ("depth0.npy", "depth1.npy")
META_FIELD = "meta.json"
SCHEMA_VERSION = 1

REQUIRED_FIELDS = (
    "key", "scene", "split", "image0", "image1", "size0", "size1", "K0", "K1", "T_0to1",
    "box0", "box1", "overlap0", "overlap1", "overlap", "scale_ratio", "gt",
)  # fmt: skip


def record_line(fields: dict) -> str:
    """A record's fields (as :func:`dataclasses.asdict` gives them) as one line of compact JSON."""
    return json.dumps(fields, separators=(",", ":"))


@dataclass
class PairRecord:
    """One training/validation pair and its ground truth.

    Attributes:
        key: unique sample key, no dots (``<scene>__<i>__<j>`` with view indices).
        scene, split: scene id and ``"train"`` / ``"val"``.
        image0, image1: image paths relative to the source root (absolute when outside it).
        size0, size1: ``[W, H]`` of the images as stored in the shard.
        K0, K1: ``3x3`` intrinsics of the stored images.
        T_0to1: ``4x4`` relative pose, camera 0 -> camera 1.
        box0, box1: ``[x0, y0, x1, y1]`` overlap boxes in stored-image pixels.
        overlap0, overlap1: share of each image's valid pixels (or sparse points) seen by the other.
        overlap: ``min(overlap0, overlap1)``.
        scale_ratio: paper Eq. 5 on the two boxes (>= 1).
        gt: ``"dense"`` (depth reprojection), ``"points"`` (the same, of depth interpolated from SfM points) or
            ``"sparse"`` (covisible SfM points).
        covisible_points: sparse 3D points the two views share (0 when unknown).
        depth_size0, depth_size1: ``[Wd, Hd]`` of the stored depth maps (``None`` when sparse).
        depth_unit0, depth_unit1: scene units per stored depth unit.
        source_size0, source_size1: ``[W, H]`` of the original images.
        depth_tolerance: relative depth tolerance the labels were computed with.
        stride: pixel stride of the labelling grid (in original pixels).
    """

    key: str
    scene: str
    split: str
    image0: str
    image1: str
    size0: list[int]
    size1: list[int]
    K0: list[list[float]]
    K1: list[list[float]]
    T_0to1: list[list[float]]
    box0: list[float]
    box1: list[float]
    overlap0: float
    overlap1: float
    overlap: float
    scale_ratio: float
    gt: str
    covisible_points: int = 0
    depth_size0: list[int] | None = None
    depth_size1: list[int] | None = None
    depth_unit0: float = 1.0
    depth_unit1: float = 1.0
    source_size0: list[int] = field(default_factory=list)
    source_size1: list[int] = field(default_factory=list)
    depth_tolerance: float | None = None
    stride: int | None = None
    schema: int = SCHEMA_VERSION

    @property
    def geometry(self) -> PairGeometry:
        """Both cameras (of the stored images) and ``T_0to1``."""
        return PairGeometry(
            Camera(self.K0, *self.size0), Camera(self.K1, *self.size1), Pose(np.array(self.T_0to1, np.float64))
        )

    def to_json(self) -> str:
        """One line of JSON, keys in a fixed order (byte-identical for identical records)."""
        return record_line(asdict(self))

    @classmethod
    def from_json(cls, text: str | bytes) -> PairRecord:
        """Parse and check a record (:func:`oetr.data.record_checks.check_record`) before building it.

        Raises:
            ValueError: not JSON, not an object, a missing or malformed field (named).
        """
        try:
            data = json.loads(text)
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ValueError(f"pair record is not JSON ({e})") from e
        except RecursionError as e:  # hostile nesting: refused, never allowed to unwind the reader
            raise ValueError("pair record is nested too deeply") from e
        if not isinstance(data, dict):
            raise ValueError("pair record is not a JSON object")
        missing = [name for name in REQUIRED_FIELDS if name not in data]
        if missing:
            raise ValueError(f"pair record lacks {', '.join(missing)}")
        known = {k: v for k, v in data.items() if k in cls.__dataclass_fields__}
        check_record({**{f.name: f.default for f in fields(cls) if f.default is not MISSING}, **known})
        return cls(**known)

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first malformed field (:func:`oetr.data.record_checks.check_record`)."""
        check_record(asdict(self))
