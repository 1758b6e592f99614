"""COLMAP models through pycolmap: finding, reading (:func:`oetr.data.colmap_model.read_colmap_model`, the
binary files checked first), undistorting and writing them, and the views of a model. pycolmap comes from
:mod:`oetr.utils.colmap` (after cv2)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from datagen.errors import BadInputError, SkipCounter
from datagen.io import IMAGE_SUFFIXES
from datagen.scene import View
from oetr.data.colmap_model import ColmapModelError, is_model_dir, read_colmap_model
from oetr.geometry.cameras import Camera, Pose
from oetr.utils.colmap import pycolmap

DepthLookup = Callable[[str], "tuple[Path, str] | None"]

PINHOLE_MODELS = {"SIMPLE_PINHOLE", "PINHOLE"}
# Perspective models that reduce to a pinhole when all their distortion parameters are zero.
ZERO_DISTORTION_OK = {"SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV"}
MODEL_SUBDIRS = ("sparse", "sparse/0", "sparse-txt", "reconstruction", "model", ".")


def find_model_dir(workspace: Path) -> Path | None:
    """The model folder of a workspace: ``sparse/``, ``sparse/0/``, ``sparse-txt/``, ... or itself."""
    for sub in MODEL_SUBDIRS:
        if is_model_dir(workspace / sub):
            return (workspace / sub).resolve()
    return None


def read_model(model_dir: Path) -> pycolmap.Reconstruction:
    """Read a binary or text model (:func:`oetr.data.colmap_model.read_colmap_model`); a missing or corrupt one
    raises ``BadInputError`` (naming the file when the binary layout says which)."""
    try:
        return read_colmap_model(model_dir)
    except ColmapModelError as e:
        raise BadInputError(e.path, e.problem, e.kind) from e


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
        depth_for: image name -> ``(depth file, format)``, ``(None, "points")`` for depth interpolated from its
            points (:mod:`datagen.point_depth`), or ``None`` when it has no depth.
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
        cam_from_world = Pose.from_rigid3d(image.cam_from_world())
        xyz = np.array([rec.points3D[pid].xyz for _, pid in observed], dtype=np.float64).reshape(-1, 3)
        views.append(
            View(
                name=image.name,
                image_path=path,
                camera=Camera(pinhole_K(camera, model_dir), int(camera.width), int(camera.height)),
                cam_from_world=cam_from_world,
                depth_path=depth[0] if depth else None,
                depth_format=depth[1] if depth else None,
                keypoints=np.array([xy for xy, _ in observed], dtype=np.float64).reshape(-1, 2),
                point3D_ids=np.array([pid for _, pid in observed], dtype=np.int64),
                point_depths=cam_from_world.transform(xyz)[:, 2],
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
