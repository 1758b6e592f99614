"""Scene layouts that the source and build-safety tests write: the glue-factory layout and a COLMAP workspace of a
synthetic scene."""

from __future__ import annotations

import shutil

import cv2  # noqa: F401  (cv2 before pycolmap)
import numpy as np
import pycolmap

from datagen.io import write_depth_h5
from datagen.sources import open_source

SCENE = "synth000"


def _glue_factory_layout(synthetic_root, reference, dest, drop_pose_of=None):
    """images + depth_undistorted/ + scene_info/<scene>.npz (pickled object arrays), no sparse model."""
    (dest / "Undistorted_SfM" / SCENE).mkdir(parents=True)
    shutil.copytree(synthetic_root / "Undistorted_SfM" / SCENE / "images", dest / "Undistorted_SfM" / SCENE / "images")
    (dest / "depth_undistorted" / SCENE).mkdir(parents=True)
    (dest / "scene_info").mkdir()
    image_paths, depth_paths, intrinsics, poses = [], [], [], []
    for view in reference.views:
        stem = view.name.rsplit(".", 1)[0]
        write_depth_h5(dest / "depth_undistorted" / SCENE / f"{stem}.h5", view.load_depth())
        image_paths.append(f"Undistorted_SfM/{SCENE}/images/{view.name}")
        depth_paths.append(f"depth_undistorted/{SCENE}/{stem}.h5")
        intrinsics.append(view.camera.K)
        poses.append(None if view.name == drop_pose_of else view.cam_from_world.matrix)
    image_paths.append(None)  # D2-Net marks images without usable depth like this
    depth_paths.append(None)
    intrinsics.append(None)
    poses.append(None)
    # A 1-D object array of matrices, as D2-Net writes it (the extra 0 stops numpy stacking them).
    arrays = {
        k: np.array([*v, 0], dtype=object)[:-1]
        for k, v in {
            "image_paths": image_paths,
            "depth_paths": depth_paths,
            "intrinsics": intrinsics,
            "poses": poses,
        }.items()
    }
    np.savez(dest / "scene_info" / f"{SCENE}.npz", **arrays)
    return dest


def colmap_workspace(synthetic_root, dest, text: bool, with_depth: bool = True):
    """A COLMAP workspace (images/, sparse/, stereo/depth_maps/) made from a synthetic scene."""
    rec = pycolmap.Reconstruction(synthetic_root / "Undistorted_SfM" / SCENE / "sparse")
    (dest / "sparse").mkdir(parents=True)
    (rec.write_text if text else rec.write_binary)(dest / "sparse")
    shutil.copytree(synthetic_root / "Undistorted_SfM" / SCENE / "images", dest / "images")
    if with_depth:
        reference = open_source("megadepth", synthetic_root).load_scene(SCENE)
        (dest / "stereo" / "depth_maps").mkdir(parents=True)
        for view in reference.views:
            depth = view.load_depth()
            pycolmap.DepthMap.from_array(depth, 0.0, float(depth.max())).write(
                str(dest / "stereo" / "depth_maps" / f"{view.name}.geometric.bin")
            )
    return dest
