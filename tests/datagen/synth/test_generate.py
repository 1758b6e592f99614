"""What ``datagen synth`` writes: the same files for a seed, no overwrite, exact geometry read back."""

from __future__ import annotations

import hashlib
import json
import pickle

import numpy as np
import pytest

from datagen.errors import BadInputError
from datagen.sources import open_source
from datagen.synth.generate import SynthSettings, write_synthetic
from datagen.synth.world import World


def test_same_seed_same_files_with_any_number_of_workers(tmp_path):
    config = SynthSettings(scenes=2, views=3, seed=3, long_side=128, points_per_view=50)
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
    write_synthetic(tmp_path, SynthSettings(scenes=1, views=2, long_side=96, points_per_view=20), progress=False)
    with pytest.raises(BadInputError, match="another configuration"):
        write_synthetic(tmp_path, SynthSettings(scenes=1, views=3, long_side=96), progress=False)


def test_a_dataset_written_before_a_setting_existed_is_read_as_the_default(tmp_path):
    config = SynthSettings(scenes=1, views=2, long_side=96, points_per_view=20)
    write_synthetic(tmp_path, config, progress=False)
    marker = tmp_path / "synthetic.json"
    stored = json.loads(marker.read_text())
    for key in ("planar_distance", "max_tilt", "appearance_share"):  # settings added later
        del stored["config"][key]
    marker.write_text(json.dumps(stored))
    assert write_synthetic(tmp_path, config, progress=False) == ["synth000"]
    with pytest.raises(BadInputError, match="another configuration"):
        write_synthetic(tmp_path, SynthSettings(scenes=1, views=2, long_side=96, points_per_view=20, max_tilt=70))


def test_appearance_changes_the_pixels_and_never_the_geometry(tmp_path):
    settings = {"scenes": 1, "views": 3, "seed": 4, "long_side": 96, "points_per_view": 20, "planar_share": 1.0}
    for name, share in (("plain", 0.0), ("changed", 1.0)):
        write_synthetic(tmp_path / name, SynthSettings(**settings, appearance_share=share), progress=False)
    plain, changed = (open_source("synthetic", tmp_path / n).load_scene("synth000") for n in ("plain", "changed"))
    for a, b in zip(plain.views, changed.views, strict=True):
        np.testing.assert_array_equal(a.camera.K, b.camera.K)
        np.testing.assert_array_equal(a.cam_from_world.R, b.cam_from_world.R)
        np.testing.assert_array_equal(a.load_depth(), b.load_depth())
        assert np.abs(a.load_image().astype(int) - b.load_image().astype(int)).mean() > 10


def test_bad_settings_and_empty_texture_folders_fail_before_rendering(tmp_path):
    with pytest.raises(ValueError, match="planar_share"):
        SynthSettings(planar_share=1.5)
    with pytest.raises(ValueError, match="photometric"):
        SynthSettings(photometric=1.0)
    with pytest.raises(ValueError, match="planar_distance"):
        SynthSettings(planar_distance=(2.0, 1.0))
    with pytest.raises(ValueError, match="max_tilt"):
        SynthSettings(max_tilt=89)
    with pytest.raises(ValueError, match="appearance_share"):
        SynthSettings(appearance_share=-0.1)
    (tmp_path / "photos").mkdir()
    with pytest.raises(BadInputError, match="holds no images"):
        write_synthetic(tmp_path / "out", SynthSettings(textures=str(tmp_path / "photos")), progress=False, workers=2)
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
    write_synthetic(root, SynthSettings(scenes=1, views=14, seed=1, long_side=160, points_per_view=150), progress=False)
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
