"""Each source reads a scene the test makes; bad views and scenes are counted or refused clearly."""

from __future__ import annotations

import shutil

import cv2  # noqa: F401  (cv2 before pycolmap)
import numpy as np
import pycolmap
import pytest
from source_layouts import SCENE, _glue_factory_layout, colmap_workspace

from datagen.errors import BadInputError, SkipCounter
from datagen.io import write_depth_h5
from datagen.scene import select_scenes
from datagen.sources import load_scenes, open_source


@pytest.fixture(scope="module")
def reference(synthetic_root):
    return open_source("megadepth", synthetic_root).load_scene(SCENE)


def _same_views(a, b):
    assert [v.name for v in a.views] == [v.name for v in b.views]
    for va, vb in zip(a.views, b.views, strict=True):
        np.testing.assert_allclose(va.camera.K, vb.camera.K, atol=1e-9)
        np.testing.assert_allclose(va.cam_from_world.matrix, vb.cam_from_world.matrix, atol=1e-9)
        assert va.camera.size == vb.camera.size


@pytest.mark.parametrize("text", [False, True], ids=["binary", "text"])
def test_colmap_workspace_with_dense_depth(synthetic_root, reference, tmp_path, text):
    ws = colmap_workspace(synthetic_root, tmp_path / "ws", text=text)
    source = open_source("colmap", ws)
    assert source.scene_ids() == ["ws"]
    scene = source.load_scene("ws")
    _same_views(scene, reference)
    assert all(v.depth_format == "colmap" for v in scene.views)
    for va, vb in zip(scene.views, reference.views, strict=True):
        assert np.array_equal(va.load_depth(), vb.load_depth())
    pairs, counts = scene.covisibility()
    ref_pairs, ref_counts = reference.covisibility()
    assert np.array_equal(pairs, ref_pairs) and np.array_equal(counts, ref_counts)


def test_colmap_sparse_only_and_folder_of_workspaces(synthetic_root, reference, tmp_path):
    colmap_workspace(synthetic_root, tmp_path / "many" / "b", text=True, with_depth=False)
    colmap_workspace(synthetic_root, tmp_path / "many" / "a", text=False, with_depth=False)
    (tmp_path / "many" / "not_a_workspace").mkdir()
    source = open_source("colmap", tmp_path / "many")
    assert source.scene_ids() == ["a", "b"]
    scene = source.load_scene("b")
    assert not scene.has_dense_depth and len(scene.point3D_ids) == len(reference.point3D_ids)


def _distort(ws, k: float):
    rec = pycolmap.Reconstruction(ws / "sparse")
    for camera in rec.cameras.values():
        f, cx, cy = camera.params[0], camera.params[2], camera.params[3]
        camera.model = pycolmap.CameraModelId.SIMPLE_RADIAL
        camera.params = [f, cx, cy, k]
    rec.write_binary(ws / "sparse")


def test_distorted_cameras_are_refused_with_the_way_out(synthetic_root, tmp_path):
    ws = colmap_workspace(synthetic_root, tmp_path / "ws", text=False, with_depth=False)
    _distort(ws, 0.05)
    with pytest.raises(BadInputError, match=r"SIMPLE_RADIAL model with distortion.*--undistort-to") as err:
        open_source("colmap", ws).load_scene("ws")
    assert err.value.reason == "distorted-camera"


def test_zero_distortion_is_a_pinhole(synthetic_root, reference, tmp_path):
    """A SIMPLE_RADIAL camera with k = 0 is read as the pinhole it is: the whole K (focal lengths, principal
    point, no skew), the image size and the pose of every view as the reference's, the images read in place."""
    ws = colmap_workspace(synthetic_root, tmp_path / "ws", text=False, with_depth=False)
    _distort(ws, 0.0)
    scene = open_source("colmap", ws).load_scene("ws")
    assert [v.name for v in scene.views] == [v.name for v in reference.views]
    for view, expected in zip(scene.views, reference.views, strict=True):
        np.testing.assert_allclose(view.camera.K, expected.camera.K, rtol=1e-6)
        assert (view.camera.width, view.camera.height) == (expected.camera.width, expected.camera.height)
        np.testing.assert_allclose(view.cam_from_world.matrix, expected.cam_from_world.matrix, atol=1e-6)
        assert view.image_path.parent == ws / "images"


def test_undistort_to(synthetic_root, tmp_path):
    ws = colmap_workspace(synthetic_root, tmp_path / "ws", text=False, with_depth=False)
    _distort(ws, 0.05)
    scene = open_source("colmap", ws, undistort_to=tmp_path / "undistorted").load_scene("ws")
    assert len(scene.views) == 5
    assert (tmp_path / "undistorted" / "ws" / "images" / scene.views[0].name).is_file()
    for view in scene.views:
        assert view.camera.K[0, 1] == 0 and view.load_image().shape[:2] == (view.camera.height, view.camera.width)


def test_missing_and_unregistered_images_are_counted(synthetic_root, tmp_path):
    ws = colmap_workspace(synthetic_root, tmp_path / "ws", text=False, with_depth=False)
    images = sorted((ws / "images").iterdir())
    images[0].unlink()
    shutil.copy(images[1], ws / "images" / "stray.jpg")
    scene = open_source("colmap", ws).load_scene("ws")
    assert len(scene.views) == 4
    assert scene.skipped.as_dict() == {"missing-image": 1, "no-pose": 1}


def test_scene_without_usable_view_is_one_clear_error(synthetic_root, tmp_path):
    ws = colmap_workspace(synthetic_root, tmp_path / "ws", text=False, with_depth=False)
    for image in (ws / "images").iterdir():
        image.unlink()
    with pytest.raises(BadInputError, match=r"scene ws has no usable view.*missing-image") as err:
        open_source("colmap", ws).load_scene("ws")
    assert err.value.reason == "empty-scene"
    skips = SkipCounter()
    assert list(load_scenes(open_source("colmap", ws), ["ws"], skips)) == []
    assert skips.as_dict() == {"empty-scene": 1}


def test_missing_roots_and_models(tmp_path):
    with pytest.raises(BadInputError, match="does not exist"):
        open_source("colmap", tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(BadInputError, match="no COLMAP model"):
        open_source("colmap", tmp_path / "empty").scene_ids()
    with pytest.raises(BadInputError, match="no MegaDepth scenes"):
        open_source("megadepth", tmp_path / "empty").scene_ids()


def test_glue_factory_layout_needs_the_trust_flag(synthetic_root, reference, tmp_path):
    root = _glue_factory_layout(synthetic_root, reference, tmp_path / "gf")
    source = open_source("megadepth", root)
    assert source.scene_ids() == [SCENE]
    with pytest.raises(BadInputError, match=r"pickled Python objects.*--trust-pickle") as err:
        source.load_scene(SCENE)
    assert err.value.reason == "untrusted-pickle"
    scene = open_source("megadepth", root, trust_pickle=True).load_scene(SCENE)
    _same_views(scene, reference)
    assert scene.skipped.as_dict() == {"no-image-path": 1}
    for va, vb in zip(scene.views, reference.views, strict=True):
        assert np.array_equal(va.load_depth(), vb.load_depth())


def test_loftr_scene_info_files_of_one_scene_are_one_scene_with_each_image_once(synthetic_root, reference, tmp_path):
    root = _glue_factory_layout(synthetic_root, reference, tmp_path / "gf")
    info = root / "scene_info" / f"{SCENE}.npz"
    arrays = dict(np.load(info, allow_pickle=True))
    info.unlink()
    np.savez(root / "scene_info" / "0015_0.1_0.3.npz", **arrays)
    np.savez(root / "scene_info" / "0015_0.3_0.5.npz", **{k: v[1:] for k, v in arrays.items()})  # a subset
    source = open_source("megadepth", root, trust_pickle=True)
    assert "0015" in source.scene_ids() and not any("_0." in s for s in source.scene_ids())
    scene = source.load_scene("0015")
    _same_views(scene, reference)
    assert scene.skipped.as_dict() == {"no-image-path": 1}  # the image-less entry, counted once


def test_scene_info_view_without_pose_is_skipped(synthetic_root, reference, tmp_path):
    dropped = reference.views[2].name
    root = _glue_factory_layout(synthetic_root, reference, tmp_path / "gf", drop_pose_of=dropped)
    scene = open_source("megadepth", root, trust_pickle=True).load_scene(SCENE)
    assert dropped not in [v.name for v in scene.views] and len(scene.views) == 4
    assert scene.skipped.counts["no-pose"] == 1


def test_bad_depth_files_are_skipped_per_view_by_validation(synthetic_root, tmp_path):
    root = tmp_path / "md"
    shutil.copytree(synthetic_root, root)
    scene = open_source("megadepth", root).load_scene(SCENE)
    write_depth_h5(scene.views[0].depth_path, np.ones((7, 9), np.float32) * 2.5)  # wrong size
    mask = (scene.views[1].load_depth() > 0).astype(np.float32)  # an ordinal mask in place of depth
    write_depth_h5(scene.views[1].depth_path, mask)
    checked = scene.validated(images=True, depth=True)
    assert len(checked.views) == 3
    assert checked.skipped.as_dict() == {"depth-size-mismatch": 1, "ordinal-depth": 1}


def test_scene_selection(synthetic_root):
    source = open_source("megadepth", synthetic_root)
    assert select_scenes(source.scene_ids(), ["synth001"], source.root) == ["synth001"]
    with pytest.raises(BadInputError, match="unknown scene\\(s\\) 0015; available: synth000, synth001"):
        select_scenes(source.scene_ids(), ["0015"], source.root)


def test_colmap_model_dir_relative_to_each_workspace(synthetic_root, tmp_path):
    for name in ("a", "b"):
        ws = colmap_workspace(synthetic_root, tmp_path / "many" / name, text=False, with_depth=False)
        (ws / "sparse").rename(ws / "recon")
    source = open_source("colmap", tmp_path / "many", model_dir="recon")
    assert source.scene_ids() == ["a", "b"]
    assert len(source.load_scene("a").views) == 5


def test_scene_info_arrays_of_different_lengths_are_one_clear_error(synthetic_root, reference, tmp_path):
    root = _glue_factory_layout(synthetic_root, reference, tmp_path / "gf")
    info = root / "scene_info" / f"{SCENE}.npz"
    arrays = dict(np.load(info, allow_pickle=True))
    arrays["poses"] = arrays["poses"][:-2]
    np.savez(info, **arrays)
    with pytest.raises(BadInputError, match="one entry per image") as err:
        open_source("megadepth", root, trust_pickle=True).load_scene(SCENE)
    assert err.value.reason == "bad-scene-info"
