"""The synthetic renderer and dataset writer against analytic geometry."""

from __future__ import annotations

import hashlib
import json
import pickle

import numpy as np
import pytest

from datagen.errors import BadInputError
from datagen.sources import open_source
from datagen.sources.synthetic import SynthConfig, write_synthetic
from datagen.synth.appearance import changed_appearance
from datagen.synth.cameras import intrinsics, look_at
from datagen.synth.render import Renderer
from datagen.synth.textures import TextureBank
from datagen.synth.world import Primitive, World
from oetr.geometry.cameras import Camera, Pose
from oetr.geometry.pinhole import pixel_centers, project, transform, unproject

PLANE_NORMAL_PITCH = 0.3  # radians; tilted, so that depth varies across the image


def _plane_world():
    plane = Primitive("plane", (200.0, 200.0, 0.0), (0.0, 0.0, 0.0), pitch=PLANE_NORMAL_PITCH)
    return World([plane]), plane.rotation()[:, 2]


def _cameras():
    K0, K1 = intrinsics(160, 120, 60.0), intrinsics(90, 130, 45.0)
    T0 = look_at(np.array([1.0, -8.0, 6.0]), np.array([0.5, 0.0, 0.0])).matrix
    T1 = look_at(np.array([-3.0, -5.0, 3.0]), np.array([0.0, 1.0, 0.5]), roll=0.1).matrix
    return (K0, T0, 160, 120), (K1, T1, 90, 130)


def test_depth_matches_analytic_ray_plane_intersection():
    world, normal = _plane_world()
    renderer = Renderer(world, TextureBank.procedural(1, np.random.default_rng(0), size=64))
    for K, T, w, h in _cameras():
        depth = renderer.depth(Camera(K, w, h), Pose(T))
        # Ray through each pixel centre: o + s * d with d = R^T K^-1 [x, y, 1] (camera z = 1),
        # so s is the z-depth. Plane: n . X = 0.
        origin = -T[:3, :3].T @ T[:3, 3]
        xy = pixel_centers(w, h)
        d = (np.concatenate([xy, np.ones((h, w, 1))], -1) @ np.linalg.inv(K).T) @ T[:3, :3]
        s = -(origin @ normal) / (d @ normal)
        expected = np.where(s > 0, s, 0)
        assert (depth > 0).mean() > 0.5
        np.testing.assert_allclose(depth, expected, rtol=2e-5, atol=1e-5)


def test_pixel_through_depth_and_pose_lands_on_the_plane_homography():
    world, normal = _plane_world()
    renderer = Renderer(world, TextureBank.procedural(1, np.random.default_rng(0), size=64))
    (K0, T0, w0, h0), (K1, T1, _, _) = _cameras()
    depth0 = renderer.depth(Camera(K0, w0, h0), Pose(T0))
    xy0 = pixel_centers(w0, h0, stride=7)
    d0 = depth0[xy0[..., 1].astype(int), xy0[..., 0].astype(int)]
    assert (d0 > 0).all()
    xy1, z1 = project(transform((Pose(T1) @ Pose(T0).inv()).matrix, unproject(xy0, d0, K0)), K1)
    # Analytic: the plane n.X = 0 is n0 . x_cam = d0 in camera 0 (n0 = R0 n, d0 = n0 . t0), so
    # x1 = R x + t = (R + t n0^T / d0) x and H = K1 (R + t n0^T / d0) K0^-1.
    T01 = (Pose(T1) @ Pose(T0).inv()).matrix
    n0 = T0[:3, :3] @ normal
    dist0 = n0 @ T0[:3, 3]
    H = K1 @ (T01[:3, :3] + np.outer(T01[:3, 3], n0) / dist0) @ np.linalg.inv(K0)
    ph = np.concatenate([xy0, np.ones((*xy0.shape[:2], 1))], -1) @ H.T
    expected = ph[..., :2] / ph[..., 2:]
    assert (z1 > 0).all()
    assert np.abs(xy1 - expected).max() < 1e-2  # sub-pixel (float32 depth limits it to ~1e-4 px)


def test_same_seed_same_files_with_any_number_of_workers(tmp_path):
    config = SynthConfig(scenes=2, views=3, seed=3, long_side=128, points_per_view=50)
    digests = []
    for run, workers in (("a", 1), ("b", 2)):
        write_synthetic(tmp_path / run, config, progress=False, workers=workers)
        files = sorted(p for p in (tmp_path / run).rglob("*") if p.is_file())
        digests.append(
            {
                p.relative_to(tmp_path / run).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
                for p in files
                if p.suffix != ".h5"
            }
        )  # HDF5 headers hold timestamps
    assert digests[0] == digests[1]
    assert any(name.endswith(".jpg") for name in digests[0])


def test_other_config_in_same_folder_is_refused(tmp_path):
    write_synthetic(tmp_path, SynthConfig(scenes=1, views=2, long_side=96, points_per_view=20), progress=False)
    with pytest.raises(BadInputError, match="another configuration"):
        write_synthetic(tmp_path, SynthConfig(scenes=1, views=3, long_side=96), progress=False)


def test_a_dataset_written_before_a_setting_existed_is_read_as_the_default(tmp_path):
    config = SynthConfig(scenes=1, views=2, long_side=96, points_per_view=20)
    write_synthetic(tmp_path, config, progress=False)
    marker = tmp_path / "synthetic.json"
    stored = json.loads(marker.read_text())
    for key in ("planar_distance", "max_tilt", "appearance_share"):  # settings added later
        del stored["config"][key]
    marker.write_text(json.dumps(stored))
    assert write_synthetic(tmp_path, config, progress=False) == ["synth000"]
    with pytest.raises(BadInputError, match="another configuration"):
        write_synthetic(tmp_path, SynthConfig(scenes=1, views=2, long_side=96, points_per_view=20, max_tilt=70))


def test_changed_appearances_darken_drop_colour_or_flatten_and_keep_the_size():
    rng = np.random.default_rng(0)
    image = (rng.random((60, 80, 3)) * 255).astype(np.uint8)
    night = changed_appearance(image, "night", rng)
    thermal = changed_appearance(image, "thermal", rng)
    flat = changed_appearance(image, "low-texture", rng)
    assert night.shape == thermal.shape == flat.shape == image.shape
    assert night.mean() < 0.6 * image.mean()
    assert (thermal[..., 0] == thermal[..., 1]).all() and (thermal[..., 1] == thermal[..., 2]).all()
    flat_gradient, gradient = (np.abs(np.diff(x.astype(float), axis=1)).mean() for x in (flat, image))
    assert flat_gradient < 0.3 * gradient
    assert (changed_appearance(image, "same", rng) == image).all()
    with pytest.raises(ValueError, match="appearance must be one of"):
        changed_appearance(image, "infrared", rng)


def test_appearance_changes_the_pixels_and_never_the_geometry(tmp_path):
    settings = {"scenes": 1, "views": 3, "seed": 4, "long_side": 96, "points_per_view": 20, "planar_share": 1.0}
    for name, share in (("plain", 0.0), ("changed", 1.0)):
        write_synthetic(tmp_path / name, SynthConfig(**settings, appearance_share=share), progress=False)
    plain, changed = (open_source("synthetic", tmp_path / n).load_scene("synth000") for n in ("plain", "changed"))
    for a, b in zip(plain.views, changed.views, strict=True):
        np.testing.assert_array_equal(a.camera.K, b.camera.K)
        np.testing.assert_array_equal(a.cam_from_world.R, b.cam_from_world.R)
        np.testing.assert_array_equal(a.load_depth(), b.load_depth())
        assert np.abs(a.load_image().astype(int) - b.load_image().astype(int)).mean() > 10


def test_bad_settings_and_empty_texture_folders_fail_before_rendering(tmp_path):
    with pytest.raises(ValueError, match="planar_share"):
        SynthConfig(planar_share=1.5)
    with pytest.raises(ValueError, match="photometric"):
        SynthConfig(photometric=1.0)
    with pytest.raises(ValueError, match="planar_distance"):
        SynthConfig(planar_distance=(2.0, 1.0))
    with pytest.raises(ValueError, match="max_tilt"):
        SynthConfig(max_tilt=89)
    with pytest.raises(ValueError, match="appearance_share"):
        SynthConfig(appearance_share=-0.1)
    (tmp_path / "photos").mkdir()
    with pytest.raises(BadInputError, match="holds no images"):
        write_synthetic(tmp_path / "out", SynthConfig(textures=str(tmp_path / "photos")), progress=False, workers=2)
    assert not (tmp_path / "out").exists()


def test_bad_input_errors_survive_a_worker_process():
    """Raised in a rendering worker, the error reaches the parent as itself (and the CLI prints one line)."""
    error = pickle.loads(pickle.dumps(BadInputError("textures/a.jpg", "not a decodable image", "unreadable")))
    assert isinstance(error, BadInputError) and error.reason == "unreadable"
    assert str(error) == "textures/a.jpg: not a decodable image"


def test_dataset_reads_back_with_exact_geometry(synthetic_root):
    source = open_source("synthetic", synthetic_root)
    assert source.scene_ids() == ["synth000", "synth001"]
    scene = source.load_scene("synth000")
    assert scene.source == "synthetic" and len(scene.views) == 5 and scene.has_dense_depth
    world = World.from_json(json.loads((synthetic_root / "Undistorted_SfM/synth000/world.json").read_text()))
    # Every sparse observation is the exact projection of its 3D point.
    xyz = dict(zip(scene.point3D_ids.tolist(), scene.points3D, strict=True))
    for view in scene.views:
        pts = np.array([xyz[i] for i in view.point3D_ids])
        xy, z = view.camera.project(view.cam_from_world.transform(pts))
        assert (z > 0).all()
        np.testing.assert_allclose(xy, view.keypoints, atol=1e-6)
        # Depth at the observation agrees with the point's z (to the float32 depth precision).
        depth = view.load_depth()
        d = depth[view.keypoints[:, 1].astype(int), view.keypoints[:, 0].astype(int)]
        assert np.all(np.abs(d - z) < 0.005 * z)
    assert len(world.primitives) >= 3


def test_views_vary_in_size_orientation_and_scale(tmp_path):
    root = tmp_path / "s"
    write_synthetic(root, SynthConfig(scenes=1, views=14, seed=1, long_side=160, points_per_view=150), progress=False)
    scene = open_source("synthetic", root).load_scene("synth000")
    assert {v.camera.width > v.camera.height for v in scene.views} == {True, False}
    # Scale ratio of paper Eq. 5 on the boxes of the points two views share: some pairs reach 4.
    ratios = []
    pairs, _ = scene.covisibility()
    for i, j in pairs:
        a, b = scene.views[i], scene.views[j]
        common, ia, ib = np.intersect1d(a.point3D_ids, b.point3D_ids, return_indices=True)
        if len(common) < 10:
            continue
        wa, ha = np.ptp(a.keypoints[ia], axis=0)
        wb, hb = np.ptp(b.keypoints[ib], axis=0)
        ratios.append(max(wa / wb, wb / wa, ha / hb, hb / ha))
    assert max(ratios) >= 4
