"""COLMAP models through pycolmap: finding, reading, undistorting and writing them.

``cv2`` is imported before ``pycolmap`` on purpose: the other order makes ``cv2.imwrite`` of PNG
files abort the process (the two bundle clashing zlib builds). Import pycolmap from here only.
"""

from __future__ import annotations

import functools
import mmap
import struct
from collections.abc import Callable
from pathlib import Path

import cv2  # noqa: F401  (must precede pycolmap, see the module docstring)
import numpy as np
import pycolmap

from datagen.errors import BadInputError, SkipCounter
from datagen.io import IMAGE_SUFFIXES
from datagen.scene import View
from oetr.geometry.cameras import Camera, Pose

DepthLookup = Callable[[str], "tuple[Path, str] | None"]

PINHOLE_MODELS = {"SIMPLE_PINHOLE", "PINHOLE"}
# Perspective models that reduce to a pinhole when all their distortion parameters are zero.
ZERO_DISTORTION_OK = {"SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV"}
MODEL_SUBDIRS = ("sparse", "sparse/0", "sparse-txt", "reconstruction", "model", ".")


def is_model_dir(path: Path) -> bool:
    """True when ``path`` holds a COLMAP model (binary or text)."""
    return any((path / f"cameras{ext}").is_file() and (path / f"images{ext}").is_file() for ext in (".bin", ".txt"))


def find_model_dir(workspace: Path) -> Path | None:
    """The model folder of a workspace: ``sparse/``, ``sparse/0/``, ``sparse-txt/``, ... or itself."""
    for sub in MODEL_SUBDIRS:
        if is_model_dir(workspace / sub):
            return (workspace / sub).resolve()
    return None


def read_model(model_dir: Path) -> pycolmap.Reconstruction:
    """Read a binary or text model; a missing or corrupt one raises ``BadInputError`` (naming the file
    when the binary layout says which)."""
    if not is_model_dir(model_dir):
        raise BadInputError(model_dir, "no COLMAP model here (cameras.bin/images.bin or .txt)", "no-model")
    check_binary_model(model_dir)
    try:
        return pycolmap.Reconstruction(model_dir)
    except Exception as e:  # pycolmap raises ValueError, RuntimeError, IndexError, MemoryError, ... on bad files
        raise BadInputError(model_dir, f"cannot read the COLMAP model ({type(e).__name__}: {e})", "bad-model") from e


BINARY_FILES = ("cameras.bin", "images.bin", "points3D.bin")  # all three: COLMAP reads the binary model


def check_binary_model(model_dir: Path) -> None:
    """Walk the records of a binary model's files (COLMAP's layout: ``rigs.bin`` and ``frames.bin`` when
    present, ``cameras.bin``, ``images.bin``, ``points3D.bin``) without reading their values.

    COLMAP reads them without checking the stream: a truncated or garbage file makes it read past the end,
    allocate what a garbage count says, fail with an unrelated ``IndexError``, or loop for ever. Here a
    count that the rest of the file cannot hold, or a record that runs past its end, is one
    ``BadInputError`` naming the file. Text models are left to pycolmap (its text reader checks).
    """
    if not all((model_dir / name).is_file() for name in BINARY_FILES):
        return
    for name, walk in _WALKERS.items():
        path = model_dir / name
        if path.is_file():
            with _BinaryFile(path) as records:
                walk(records)


class _BinaryFile:
    """Bounds-checked reading of one binary model file (little-endian, as COLMAP writes it)."""

    def __init__(self, path: Path):
        self.path, self.pos = path, 0
        self._file = open(path, "rb")  # noqa: SIM115  (closed by __exit__)
        size = path.stat().st_size
        self.data = mmap.mmap(self._file.fileno(), 0, access=mmap.ACCESS_READ) if size else b""

    def __enter__(self) -> _BinaryFile:
        return self

    def __exit__(self, *exc) -> None:
        if isinstance(self.data, mmap.mmap):
            self.data.close()
        self._file.close()

    def error(self, problem: str) -> BadInputError:
        return BadInputError(self.path, f"truncated or corrupt COLMAP model file ({problem})", "bad-model")

    def _cut(self, what: str) -> BadInputError:
        return self.error(f"the file ends at byte {len(self.data)}, inside {what}")

    def take(self, fmt: str, what: str) -> tuple:
        size = struct.calcsize(fmt)
        if self.pos + size > len(self.data):
            raise self._cut(what)
        values = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += size
        return values

    def skip(self, size: int, what: str) -> None:
        if self.pos + size > len(self.data):
            raise self._cut(what)
        self.pos += size

    def count(self, what: str, min_record: int) -> int:
        """A record count, checked against the bytes left (each record takes at least ``min_record``)."""
        (n,) = self.take("<Q", f"the number of {what}")
        left = len(self.data) - self.pos
        if n * min_record > left:
            raise self.error(f"it counts {n} {what}, more than the {left} bytes after the count can hold")
        return n

    def string(self, what: str) -> None:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise self._cut(what)
        self.pos = end + 1


def _walk_rigs(f: _BinaryFile) -> None:
    for i in range(f.count("rigs", 8)):
        _, sensors = f.take("<II", f"rig {i}")
        if sensors > 0:
            f.take("<iI", f"rig {i}'s reference sensor")
        for j in range(max(sensors - 1, 0)):
            (_, _, has_pose) = f.take("<iIB", f"rig {i}'s sensor {j}")
            if has_pose:
                f.skip(7 * 8, f"rig {i}'s sensor {j} pose")


def _walk_cameras(f: _BinaryFile) -> None:
    for i in range(f.count("cameras", 24)):
        _, model_id, _, _ = f.take("<IiQQ", f"camera {i}")
        params = _camera_params(model_id)
        if params is None:
            raise f.error(f"camera {i} has camera model id {model_id}, which COLMAP does not know")
        f.skip(8 * params, f"camera {i}'s parameters")


def _walk_frames(f: _BinaryFile) -> None:
    for i in range(f.count("frames", 68)):
        f.skip(8 + 7 * 8, f"frame {i}")
        (data_ids,) = f.take("<I", f"frame {i}")
        f.skip(16 * data_ids, f"frame {i}'s data ids")


def _walk_images(f: _BinaryFile) -> None:
    for i in range(f.count("images", 4 + 7 * 8 + 4 + 1 + 8)):
        f.skip(4 + 7 * 8 + 4, f"image {i}")
        f.string(f"image {i}'s name")
        (points,) = f.take("<Q", f"image {i}'s number of 2D points")
        f.skip(24 * points, f"image {i}'s {points} 2D points")


def _walk_points3D(f: _BinaryFile) -> None:
    for i in range(f.count("3D points", 43 + 8)):
        f.skip(43, f"3D point {i}")
        (track,) = f.take("<Q", f"3D point {i}'s track length")
        f.skip(8 * track, f"3D point {i}'s track of {track}")


# In COLMAP's reading order.
_WALKERS = {
    "rigs.bin": _walk_rigs,
    "cameras.bin": _walk_cameras,
    "frames.bin": _walk_frames,
    "images.bin": _walk_images,
    "points3D.bin": _walk_points3D,
}


@functools.cache
def _camera_params(model_id: int) -> int | None:
    """How many parameters COLMAP's camera model ``model_id`` has; ``None`` for an unknown id."""
    try:
        return len(pycolmap.Camera.create_from_model_id(1, pycolmap.CameraModelId(model_id), 1.0, 1, 1).params)
    except (ValueError, TypeError, RuntimeError):
        return None


def pinhole_K(camera: pycolmap.Camera, where: Path) -> np.ndarray:
    """``(3, 3)`` K of an undistorted camera; distorted ones raise ``BadInputError``.

    Never use a distorted camera's K as if it were a pinhole: reprojection would be wrong far
    from the centre. Models with all distortion parameters exactly zero are accepted.
    """
    name = camera.model.name
    extra = np.asarray(camera.params)[list(camera.extra_params_idxs())]
    if name in PINHOLE_MODELS or (name in ZERO_DISTORTION_OK and not np.any(extra)):
        return np.asarray(camera.calibration_matrix(), dtype=np.float64)
    raise BadInputError(
        where,
        f"camera {camera.camera_id} uses the {name} model with distortion {extra.tolist()}; undistort the "
        "workspace first (pass --undistort-to DIR, which runs COLMAP's image undistorter via pycolmap, "
        "or run `colmap image_undistorter`)",
        "distorted-camera",
    )


def has_distortion(rec: pycolmap.Reconstruction) -> bool:
    for camera in rec.cameras.values():
        try:
            pinhole_K(camera, Path("."))
        except BadInputError:
            return True
    return False


def undistort_workspace(model_dir: Path, image_dir: Path, out_dir: Path) -> Path:
    """Undistort a model and its images into a COLMAP workspace ``out_dir`` (images/, sparse/).

    Skipped when ``out_dir`` already holds an undistorted model; returns ``out_dir``.
    """
    if find_model_dir(out_dir) is None:
        out_dir.mkdir(parents=True, exist_ok=True)
        pycolmap.undistort_images(out_dir, model_dir, image_dir)
    return out_dir


def write_model(out_dir: Path, cameras, images, points) -> None:
    """Write a binary model.

    Args:
        cameras: one :class:`~oetr.geometry.cameras.Camera` per image (camera id = index + 1).
        images: list of ``(name, cam_from_world (Pose), keypoints (N, 2))``; image id = index + 1.
        points: list of ``(xyz (3,), [(image_index, keypoint_index), ...])``.
    """
    rec = pycolmap.Reconstruction()
    for i, camera in enumerate(cameras):
        rec.add_camera_with_trivial_rig(
            pycolmap.Camera(
                model="PINHOLE", width=camera.width, height=camera.height, params=camera.pinhole_params, camera_id=i + 1
            )
        )
    for i, (name, T, keypoints) in enumerate(images):
        image = pycolmap.Image(
            name=name,
            camera_id=i + 1,
            image_id=i + 1,
            points2D=[pycolmap.Point2D(np.asarray(xy, float)) for xy in keypoints],
        )
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(T.R), T.t)
        rec.add_image_with_trivial_frame(image, pose)
    for xyz, observations in points:
        track = pycolmap.Track()
        for image_index, keypoint_index in observations:
            track.add_element(image_index + 1, keypoint_index)
        rec.add_point3D(np.asarray(xyz, float), track, np.zeros(3, np.uint8))
    out_dir.mkdir(parents=True, exist_ok=True)
    rec.write_binary(out_dir)


def views_from_model(
    rec: pycolmap.Reconstruction, model_dir: Path, image_dir: Path, depth_for: DepthLookup, skips: SkipCounter
) -> tuple[list[View], np.ndarray, np.ndarray]:
    """Views of a model, with their sparse observations.

    Args:
        depth_for: image name -> ``(depth file, format)`` or ``None`` when it has no depth.
        skips: receives images without a pose (including image files in ``image_dir`` that the
            model does not register) and images whose file is missing.
    Returns:
        views, ``(P,)`` point ids and ``(P, 3)`` world points (only points seen by a kept view).
    Raises:
        BadInputError: a distorted camera (the whole model is refused, never used as if pinhole).
    """
    views = []
    for image in sorted(rec.images.values(), key=lambda im: im.name):
        if not image.has_pose:
            skips.skip(BadInputError(model_dir, f"image {image.name} has no pose (not registered)", "no-pose"))
            continue
        path = image_dir / image.name
        if not path.is_file():
            skips.skip(BadInputError(path, "image file is missing", "missing-image"))
            continue
        camera = rec.cameras[image.camera_id]
        observed = [(p.xy, p.point3D_id) for p in image.points2D if p.has_point3D()]
        depth = depth_for(image.name)
        views.append(
            View(
                name=image.name,
                image_path=path,
                camera=Camera(pinhole_K(camera, model_dir), int(camera.width), int(camera.height)),
                cam_from_world=Pose.from_rigid3d(image.cam_from_world()),
                depth_path=depth[0] if depth else None,
                depth_format=depth[1] if depth else None,
                keypoints=np.array([xy for xy, _ in observed], dtype=np.float64).reshape(-1, 2),
                point3D_ids=np.array([pid for _, pid in observed], dtype=np.int64),
            )
        )
    registered = {im.name for im in rec.images.values()}
    if image_dir.is_dir():
        for path in sorted(image_dir.rglob("*")):
            name = path.relative_to(image_dir).as_posix()
            if path.suffix.lower() in IMAGE_SUFFIXES and name not in registered:
                skips.skip(BadInputError(path, "image is not registered in the model (no pose)", "no-pose"))
    seen = np.unique(np.concatenate([v.point3D_ids for v in views])) if views else np.zeros(0, np.int64)
    xyz = np.array([rec.points3D[int(pid)].xyz for pid in seen], dtype=np.float64).reshape(-1, 3)
    return views, seen.astype(np.int64), xyz
