"""A COLMAP database made from keypoints and matches held in memory.

Images and their cameras are imported by pycolmap's own image reader (``pycolmap.import_images``): it reads
each image's size, takes the focal length from EXIF where there is one (``has_prior_focal_length``) and
guesses ``1.2 * max(W, H)`` otherwise, and makes the rig and frame that COLMAP 4 expects of every image.
Known intrinsics replace its guesses afterwards, as PINHOLE cameras with a prior focal length.

Which images share a camera (:data:`CAMERA_MODES`): ``auto`` (the default) gives one camera to the images of
one folder that have the same size and the same EXIF camera (make, model and focal length), or no EXIF focal
length at all: a folder of photos from one device, whose focal length bundle adjustment must then find.
Cameras of their own for such images (``per_image``, pycolmap's ``AUTO``) leave every focal length a guess
that no pair can correct, and the mapper finds no initial pair (pycolmap's own pipeline registered 0 of the 29
images of a real cathedral scene that way, 25 with one camera).

Conventions: keypoints are in COLMAP's pixels, ``(0, 0)`` the top-left corner of the top-left pixel and
pixel centres at ``+0.5`` (the toolkit's convention, :mod:`oetr.geometry.cameras`), and are stored unchanged
(float32); hloc's keypoints, whose ``(0, 0)`` is the centre of the top-left pixel, need ``+0.5`` first.
Matches are stored as given; verification (:mod:`oetr.sfm.reconstruct`) fills the two-view geometries.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from oetr.geometry.cameras import Camera

# One camera per folder, size and EXIF camera (see the module docstring), per image, per folder of images, for all
AUTO = "auto"
CAMERA_MODES = (AUTO, "per_image", "per_folder", "single")
EXIF_IFD, EXIF_MAKE, EXIF_MODEL, EXIF_FOCAL = 0x8769, 271, 272, 37386  # EXIF tags (the Exif IFD, its focal length)


def exif_camera(path: Path) -> tuple[str, str, float] | None:
    """``(make, model, focal length in mm)`` from an image's EXIF, ``None`` without a focal length (or
    without EXIF); only the header is read."""
    from PIL import Image

    try:
        with Image.open(path) as image:
            exif = image.getexif()
            focal = exif.get_ifd(EXIF_IFD).get(EXIF_FOCAL)
            if focal is None or not float(focal) > 0:
                return None
            return str(exif.get(EXIF_MAKE, "")).strip(), str(exif.get(EXIF_MODEL, "")).strip(), float(focal)
    except (OSError, ValueError, TypeError, ZeroDivisionError):  # no EXIF, or EXIF that does not parse
        return None


def camera_groups(
    images_dir: Path,
    names: list[str],
    sizes: Mapping[str, tuple[int, int]],
    cameras: Mapping[str, Camera] | None = None,
) -> list[list[str]]:
    """The images of ``names`` that share a camera in ``auto`` mode, groups in the order of their first
    image, names in the given order: one group per (folder, ``(W, H)`` of ``sizes``, :func:`exif_camera`), or,
    with known ``cameras``, per (folder, given intrinsics)."""
    groups: dict[tuple, list[str]] = {}
    for name in names:
        device = exif_camera(images_dir / name) if cameras is None else tuple(cameras[name].K.ravel())
        key = (str(Path(name).parent), tuple(sizes[name]), device)
        groups.setdefault(key, []).append(name)
    return list(groups.values())


def check_inputs(
    images_dir: Path, keypoints: Mapping[str, np.ndarray], matches: Mapping[tuple[str, str], np.ndarray]
) -> tuple[dict[str, np.ndarray], dict[tuple[str, str], np.ndarray]]:
    """Check keypoints and matches before anything is written; raise ``ValueError`` naming the first bad item.

    Args:
        images_dir: the folder the image names are relative to.
        keypoints: ``{image name: (N, 2) float array}``, COLMAP pixels.
        matches: ``{(name0, name1): (M, 2) int array}`` of indices into the keypoints of ``name0`` and ``name1``.
    Returns:
        The keypoints as float32 ``(N, 2)`` arrays and the matches as uint32 ``(M, 2)`` arrays, same keys.
    """
    if not keypoints:
        raise ValueError("no keypoints given")
    checked_keypoints = {}
    for name, xy in keypoints.items():
        if not (images_dir / name).is_file():
            raise ValueError(f"image {name}: no such file in {images_dir}")
        xy = np.asarray(xy)
        if xy.ndim != 2 or xy.shape[1] != 2:
            raise ValueError(f"keypoints of {name}: expected an (N, 2) array, got shape {xy.shape}")
        if not np.isfinite(xy).all():
            raise ValueError(f"keypoints of {name}: not all finite")
        checked_keypoints[name] = np.ascontiguousarray(xy, np.float32)
    checked_matches = {}
    seen = {}
    for pair, indices in matches.items():
        name0, name1 = pair
        where = f"matches of ({name0}, {name1})"
        if name0 == name1:
            raise ValueError(f"{where}: an image matched with itself")
        key = frozenset(pair)
        if key in seen:
            raise ValueError(f"{where}: the pair is given twice (also as {seen[key]})")
        seen[key] = pair
        indices = np.asarray(indices)
        if indices.ndim != 2 or indices.shape[1] != 2:
            raise ValueError(f"{where}: expected an (M, 2) array, got shape {indices.shape}")
        if indices.size and not np.issubdtype(indices.dtype, np.integer):
            raise ValueError(f"{where}: expected integer keypoint indices, got {indices.dtype}")
        for column, name in enumerate(pair):
            if name not in checked_keypoints:
                raise ValueError(f"{where}: no keypoints given for image {name}")
            count = len(checked_keypoints[name])
            bad = indices[:, column][(indices[:, column] < 0) | (indices[:, column] >= count)]
            if bad.size:
                raise ValueError(f"{where}: keypoint index {bad[0]} out of range for {name} ({count} keypoints)")
        checked_matches[pair] = np.ascontiguousarray(indices, np.uint32)
    return checked_keypoints, checked_matches


def _pinhole(camera: Camera, camera_id: int, name: str):
    from oetr.utils.colmap import pycolmap

    K = camera.K
    if abs(K[0, 1]) > 1e-9 * K[0, 0] or K[1, 0] or K[2, 0] or K[2, 1] or K[2, 2] != 1:
        raise ValueError(f"camera of {name}: a PINHOLE camera needs K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]")
    colmap_camera = pycolmap.Camera(
        model="PINHOLE", width=camera.width, height=camera.height, params=camera.pinhole_params, camera_id=camera_id
    )
    colmap_camera.has_prior_focal_length = True
    return colmap_camera


def _set_known_cameras(db, images, sizes: dict[str, tuple[int, int]], cameras: Mapping[str, Camera]) -> None:
    """Replace the image reader's cameras by the given ones; images sharing a camera (per folder, single)
    must be given the same intrinsics."""
    first_of_camera = {}
    for image in images:
        camera = cameras.get(image.name)
        if camera is None:
            raise ValueError(f"camera of {image.name}: not given (known intrinsics need a camera for every image)")
        if camera.size != sizes[image.name]:
            raise ValueError(f"camera of {image.name}: made for {camera.size}, the image is {sizes[image.name]}")
        first = first_of_camera.setdefault(image.camera_id, image.name)
        if first != image.name:
            if not np.allclose(cameras[first].K, camera.K, rtol=1e-9, atol=1e-9):
                raise ValueError(f"cameras of {first} and {image.name}: they share one COLMAP camera, but differ")
            continue
        db.update_camera(_pinhole(camera, image.camera_id, image.name))


def _import_images(
    path: Path, images_dir: Path, names: list[str], camera_mode: str, reader, cameras: Mapping[str, Camera] | None
) -> None:
    """pycolmap's image reader on ``names``; ``auto`` reads each :func:`camera_groups` group as one camera."""
    from oetr.utils.colmap import pycolmap

    if camera_mode != AUTO:
        mode = getattr(pycolmap.CameraMode, camera_mode.upper())
        pycolmap.import_images(path, images_dir, mode, image_names=names, options=reader)
        return
    from oetr.data.images import image_file_size

    sizes = {name: image_file_size(images_dir / name) for name in names}
    if cameras is not None and (missing := next((n for n in names if n not in cameras), None)):
        raise ValueError(f"camera of {missing}: not given (known intrinsics need a camera for every image)")
    for group in camera_groups(images_dir, names, sizes, cameras):
        pycolmap.import_images(path, images_dir, pycolmap.CameraMode.SINGLE, image_names=group, options=reader)


def write_database(
    path: Path,
    images_dir: Path,
    keypoints: dict[str, np.ndarray],
    matches: dict[tuple[str, str], np.ndarray],
    cameras: Mapping[str, Camera] | None = None,
    camera_mode: str = AUTO,
    camera_model: str = "SIMPLE_RADIAL",
) -> dict[str, int]:
    """Write a new database at ``path`` (replacing one there) with the images, cameras, keypoints and matches.

    Args:
        path: the database file.
        images_dir: the folder of the images; every name of ``keypoints`` is a path relative to it.
        keypoints, matches: as returned by :func:`check_inputs`.
        cameras: ``{image name: Camera}`` of known intrinsics for every image (PINHOLE, prior focal length
            set), or ``None`` for the image reader's (EXIF focal length or its guess, ``camera_model``).
        camera_mode: one of :data:`CAMERA_MODES`.
        camera_model: the COLMAP model of cameras made by the image reader (unused with ``cameras``).
    Returns:
        ``{image name: image id}``.
    """
    from oetr.utils.colmap import pycolmap

    if camera_mode not in CAMERA_MODES:
        raise ValueError(f"camera mode {camera_mode!r}: expected one of {', '.join(CAMERA_MODES)}")
    path.unlink(missing_ok=True)
    pycolmap.Database.open(path).close()  # the image reader wants an existing database
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    _import_images(path, images_dir, sorted(keypoints), camera_mode, reader, cameras)
    with pycolmap.Database.open(path) as db:
        images = db.read_all_images()
        ids = {image.name: image.image_id for image in images}
        unread = sorted(set(keypoints) - set(ids))
        if unread:
            raise ValueError(
                f"image {unread[0]}: not imported by COLMAP's image reader (unreadable, or not of the size of "
                "the other images of its shared camera; its log says which)"
            )
        sizes = {}
        for image in images:
            camera = db.read_camera(image.camera_id)
            sizes[image.name] = (camera.width, camera.height)
        for name, xy in keypoints.items():
            width, height = sizes[name]
            outside = (xy[:, 0] < 0) | (xy[:, 0] > width) | (xy[:, 1] < 0) | (xy[:, 1] > height)
            if outside.any():
                x, y = xy[np.argmax(outside)]
                raise ValueError(
                    f"keypoints of {name}: ({x:g}, {y:g}) lies outside the {width}x{height} image "
                    "(keypoints of a resized image?)"
                )
        if cameras is not None:
            _set_known_cameras(db, images, sizes, cameras)
        for name, xy in keypoints.items():
            db.write_keypoints(ids[name], xy)
        for (name0, name1), indices in matches.items():
            db.write_matches(ids[name0], ids[name1], indices)
    return ids
