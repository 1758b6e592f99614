"""Reconstruction from in-memory keypoints and matches (oetr.sfm) on a synthetic scene made on the fly:
every image registered, centres and rotations recovered, COLMAP's pixel convention kept end to end, bad
input named in one error, a failed mapping reported as 0 registered, and the report of several runs."""

from __future__ import annotations

import json
import time

import cv2  # noqa: F401  (before pycolmap)
import numpy as np
import pycolmap
import pytest
from sfm_scene import make_scene

from oetr.geometry.cameras import Camera
from oetr.sfm import ReconstructionSettings, Run, pose_accuracy, reconstruct, write_report
from oetr.sfm.database import check_inputs, write_database

ONE_THREAD = ReconstructionSettings(num_threads=1)  # pytest -n 2 on two cores


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return make_scene(tmp_path_factory.mktemp("sfm_scene"))


@pytest.fixture(scope="module")
def timed_guess(scene, tmp_path_factory):
    """The scene reconstructed with the image reader's cameras (no EXIF: focal length guessed, then refined),
    and the wall-clock seconds the call took."""
    start = time.perf_counter()
    result = reconstruct(scene.images_dir, scene.keypoints, scene.matches, tmp_path_factory.mktemp("out"), ONE_THREAD)
    return result, time.perf_counter() - start


@pytest.fixture(scope="module")
def guessed(timed_guess):
    return timed_guess[0]


def known_cameras(scene):
    return {name: camera for name, (camera, _) in scene.ground_truth.items()}


def test_every_image_registered_and_poses_recovered(scene, timed_guess):
    guessed, seconds = timed_guess
    stats = guessed.stats
    assert (stats.num_images, stats.num_registered) == (8, 8)
    assert stats.num_points3D >= 0.95 * len(scene.points)
    assert 2 < stats.mean_track_length <= 8
    assert 0 < stats.mean_reprojection_error < 0.5  # px, keypoint noise 0.2 px
    assert set(stats.observations) == set(scene.keypoints)
    assert min(stats.observations.values()) > 500
    assert guessed.num_models == 1 and guessed.num_verified_pairs == guessed.num_pairs == 28
    # Stages of real work, one after another inside the call: each took time, together no more than the call.
    assert min(guessed.timings.values()) > 0 and sum(guessed.timings.values()) <= seconds, (guessed.timings, seconds)
    model = pycolmap.Reconstruction(guessed.model_dir)
    assert guessed.model_dir == guessed.out_dir / "sparse" / "0" and model.num_reg_images() == 8
    with pycolmap.Database.open(guessed.database) as db:  # no EXIF, no prior focal length: fundamental matrices
        _, geometries = db.read_two_view_geometries()
    assert {g.config for g in geometries} == {pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED}

    accuracy = pose_accuracy(guessed.poses, scene.ground_truth)
    assert accuracy.num_registered == 8
    assert max(accuracy.position_errors.values()) < 0.01 * accuracy.scene_extent
    assert max(accuracy.rotation_errors.values()) < 1.0  # degrees, with a guessed focal length refined
    assert set(accuracy.rotation_shares.values()) == set(accuracy.position_shares.values()) == {1.0}


def test_known_intrinsics_keep_colmap_pixels_end_to_end(scene, tmp_path):
    """Keypoints in COLMAP's convention are stored unchanged, the known cameras stay as given (PINHOLE, prior
    focal length, not refined), pycolmap projects as oetr.geometry.cameras does, and reprojection errors are noise."""
    cameras = known_cameras(scene)
    result = reconstruct(scene.images_dir, scene.keypoints, scene.matches, tmp_path, ONE_THREAD, cameras=cameras)
    with pycolmap.Database.open(result.database) as db:
        for image in db.read_all_images():
            np.testing.assert_array_equal(
                db.read_keypoints(image.image_id), scene.keypoints[image.name].astype(np.float32)
            )
            camera = db.read_camera(image.camera_id)
            assert camera.model_name == "PINHOLE" and camera.has_prior_focal_length
        # A prior focal length on both sides: verified with an essential matrix.
        _, geometries = db.read_two_view_geometries()
        assert {g.config for g in geometries} == {pycolmap.TwoViewGeometryConfiguration.CALIBRATED}
    model = pycolmap.Reconstruction(result.model_dir)
    points = np.array([p.xyz for p in model.points3D.values()])
    for image in model.images.values():
        camera = cameras[image.name]
        K = camera.K
        np.testing.assert_allclose(image.camera.params, [K[0, 0], K[1, 1], K[0, 2], K[1, 2]], rtol=1e-12)
        in_camera = result.poses[image.name].transform(points)
        ours, _ = camera.project(in_camera)
        np.testing.assert_allclose(image.camera.img_from_cam(in_camera), ours, atol=1e-9)
    assert result.stats.num_registered == 8 and result.stats.mean_reprojection_error < 0.5
    accuracy = pose_accuracy(result.poses, scene.ground_truth)
    assert max(accuracy.rotation_errors.values()) < 0.2
    assert max(accuracy.position_errors.values()) < 0.003 * accuracy.scene_extent


def test_models_are_written_largest_first(tmp_path):
    """Views 0-5 and 6-9 share no matches: two models, the six-image one in sparse/0."""
    scene = make_scene(tmp_path, views=10, num_points=300)
    group = {name: int(name[len("view") : -len(".png")]) < 6 for name in scene.keypoints}
    matches = {pair: m for pair, m in scene.matches.items() if group[pair[0]] == group[pair[1]]}
    options = ReconstructionSettings(num_threads=1, mapping={"min_model_size": 3})
    result = reconstruct(scene.images_dir, scene.keypoints, matches, tmp_path / "out", options)
    assert result.num_models == 2 and result.stats.num_registered == 6
    assert set(result.poses) == {name for name, first in group.items() if first}
    sizes = [pycolmap.Reconstruction(tmp_path / "out" / "sparse" / str(i)).num_reg_images() for i in range(2)]
    assert sizes == [6, 4]


def test_cameras_shared_per_folder(tmp_path):
    scene = make_scene(tmp_path, views=6, num_points=50, folders=2)
    keypoints, matches = check_inputs(scene.images_dir, scene.keypoints, scene.matches)
    path = tmp_path / "database.db"
    write_database(path, scene.images_dir, keypoints, matches, camera_mode="per_folder")
    with pycolmap.Database.open(path) as db:
        by_folder = {image.name.split("/")[0]: image.camera_id for image in db.read_all_images()}
        assert db.num_cameras() == 2 and len(set(by_folder.values())) == 2
    # Known cameras of one folder must agree: one COLMAP camera cannot hold two.
    cameras = known_cameras(scene)
    write_database(path, scene.images_dir, keypoints, matches, cameras, camera_mode="per_folder")
    first, other = sorted(name for name in cameras if name.startswith("f0/"))[:2]
    cameras[other] = Camera(np.diag([1.1, 1.1, 1.0]) @ cameras[other].K, *cameras[other].size)
    with pytest.raises(ValueError, match=f"cameras of {first} and {other}: they share one COLMAP camera"):
        write_database(path, scene.images_dir, keypoints, matches, cameras, camera_mode="per_folder")


def _jpeg(path, size, exif: dict | None = None):
    from PIL import Image

    image = Image.new("RGB", size, (90, 90, 90))
    tags = Image.Exif()
    if exif:  # make, model, and the Exif IFD's focal length (a rational, as cameras write it)
        from PIL.TiffImagePlugin import IFDRational

        tags[271], tags[272] = exif["make"], exif["model"]
        tags[0x8769] = {37386: IFDRational(round(10 * exif["focal"]), 10)}
    path.parent.mkdir(parents=True, exist_ok=True)
    image.save(path, exif=tags)


def test_auto_cameras_are_one_per_folder_size_and_exif_camera(tmp_path):
    from oetr.sfm.database import camera_groups, exif_camera

    phone, other = {"make": "Acme", "model": "P1", "focal": 4.2}, {"make": "Acme", "model": "P1", "focal": 6.0}
    files = {"a/1.jpg": ((64, 48), None), "a/2.jpg": ((64, 48), None), "a/3.jpg": ((48, 64), None),
             "a/4.jpg": ((64, 48), phone), "a/5.jpg": ((64, 48), phone), "a/6.jpg": ((64, 48), other),
             "b/1.jpg": ((64, 48), None)}  # fmt: skip
    for name, (size, exif) in files.items():
        _jpeg(tmp_path / name, size, exif)
    assert exif_camera(tmp_path / "a/4.jpg") == ("Acme", "P1", 4.2) and exif_camera(tmp_path / "a/1.jpg") is None
    sizes = {name: size for name, (size, _) in files.items()}
    groups = camera_groups(tmp_path, list(files), sizes)
    assert groups == [["a/1.jpg", "a/2.jpg"], ["a/3.jpg"], ["a/4.jpg", "a/5.jpg"], ["a/6.jpg"], ["b/1.jpg"]]


def test_auto_camera_mode_shares_a_camera_per_device(tmp_path):
    scene = make_scene(tmp_path, views=6, num_points=50, folders=2)
    keypoints, matches = check_inputs(scene.images_dir, scene.keypoints, scene.matches)
    path = tmp_path / "database.db"
    for mode, cameras in (("auto", 2), ("per_image", 6), ("single", 1)):
        write_database(path, scene.images_dir, keypoints, matches, camera_mode=mode)
        with pycolmap.Database.open(path) as db:
            assert db.num_cameras() == cameras, mode
    assert ReconstructionSettings().camera_mode == "auto"


def test_a_negative_min_model_size_is_refused_before_mapping(small_scene, tmp_path):
    options = ReconstructionSettings(num_threads=1, mapping={"min_model_size": -4})
    with pytest.raises(ValueError, match="min_model_size must not be negative"):
        reconstruct(small_scene.images_dir, small_scene.keypoints, small_scene.matches, tmp_path, options)


@pytest.fixture(scope="module")
def small_scene(tmp_path_factory):
    return make_scene(tmp_path_factory.mktemp("small"), views=3, num_points=150)


def _matches(pair, indices):
    return lambda keypoints, matches: matches.update({pair: np.asarray(indices)})


def _keypoints(name, xy):
    return lambda keypoints, matches: keypoints.update({name: np.asarray(xy)})


def _move_keypoint(keypoints, matches):
    keypoints["view1.png"][0] = [320.5, 10.0]


V0, V1 = "view0.png", "view1.png"


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (
            _matches((V0, V1), [[0, 0], [1, 150]]),
            r"matches of \(view0.png, view1.png\): keypoint index 150 out of "
            r"range for view1.png \(150 keypoints\)",
        ),
        (_matches((V0, V1), [[-1, 0]]), "keypoint index -1 out of range for view0.png"),
        (_keypoints("missing.png", np.zeros((3, 2))), "image missing.png: no such file in"),
        (
            _matches((V0, "nokeys.png"), [[0, 0]]),
            r"matches of \(view0.png, nokeys.png\): no keypoints given for "
            "image nokeys.png",
        ),
        (_keypoints("view2.png", np.zeros((4, 3))), r"keypoints of view2.png: expected an \(N, 2\) array, got shape"),
        (_keypoints("view2.png", np.full((4, 2), np.nan)), "keypoints of view2.png: not all finite"),
        (_matches((V1, V0), [[0, 0]]), r"matches of \(view1.png, view0.png\): the pair is given twice"),
        (_matches((V1, V1), [[0, 0]]), "an image matched with itself"),
        (_matches((V0, "view2.png"), [0, 1, 2]), r"expected an \(M, 2\) array"),
        (_matches((V0, "view2.png"), [[0.0, 1.0]]), "expected integer keypoint indices"),
        (_move_keypoint, r"keypoints of view1.png: \(320.5, 10\) lies outside the 320x240 image"),
    ],
    ids=[
        "index too large",
        "negative index",
        "image missing",
        "image without keypoints",
        "keypoints not (N, 2)",
        "keypoints not finite",
        "pair twice",
        "pair of one image",
        "matches not (M, 2)",
        "matches not integers",
        "keypoint outside its image",
    ],
)
def test_bad_input_names_the_item(small_scene, tmp_path, damage, message):
    keypoints = {name: xy.copy() for name, xy in small_scene.keypoints.items()}
    matches = dict(small_scene.matches)
    damage(keypoints, matches)
    with pytest.raises(ValueError, match=message):
        reconstruct(small_scene.images_dir, keypoints, matches, tmp_path, ONE_THREAD)


def test_unreadable_image_is_named(tmp_path):
    scene = make_scene(tmp_path, views=3, num_points=20)
    (scene.images_dir / "view2.png").write_bytes(b"not an image")
    with pytest.raises(ValueError, match=r"view2\.png: not a decodable image"):
        reconstruct(scene.images_dir, scene.keypoints, scene.matches, tmp_path / "out", ONE_THREAD)


def test_known_camera_of_another_size_is_refused(small_scene, tmp_path):
    cameras = known_cameras(small_scene)
    cameras["view1.png"] = cameras["view1.png"].resized(160, 120)
    with pytest.raises(ValueError, match=r"camera of view1.png: made for \(160, 120\), the image is \(320, 240\)"):
        reconstruct(small_scene.images_dir, small_scene.keypoints, small_scene.matches, tmp_path, ONE_THREAD, cameras)
    del cameras["view1.png"]
    with pytest.raises(ValueError, match=r"camera of view1\.png: not given"):
        reconstruct(small_scene.images_dir, small_scene.keypoints, small_scene.matches, tmp_path, ONE_THREAD, cameras)


def test_failed_mapping_reports_zero_registered(small_scene, tmp_path):
    """Ten random matches a pair: verification keeps none, the mapping makes no model, and everything
    downstream (accuracy, report) says 0 registered instead of failing."""
    rng = np.random.default_rng(1)
    matches = {pair: rng.integers(0, 150, (10, 2)) for pair in small_scene.matches}
    result = reconstruct(small_scene.images_dir, small_scene.keypoints, matches, tmp_path / "out", ONE_THREAD)
    assert result.model_dir is None and result.num_models == 0 and result.poses == {}
    assert (result.stats.num_images, result.stats.num_registered, result.stats.num_points3D) == (3, 0, 0)
    assert result.num_verified_pairs == 0 and result.stats.mean_track_length is None
    assert not (tmp_path / "out" / "sparse").exists()
    accuracy = pose_accuracy(result.poses, small_scene.ground_truth)
    assert accuracy.alignment is None and accuracy.num_registered == 0
    assert set(accuracy.rotation_shares.values()) == set(accuracy.position_shares.values()) == {0.0}
    json_path, md_path = write_report([Run("failed", result, accuracy)], tmp_path / "report")
    assert json.loads(json_path.read_text())["runs"][0]["reconstruction"]["stats"]["num_registered"] == 0
    assert "| failed | 0/3 | 0 | – | – |" in md_path.read_text()


def test_rerun_replaces_earlier_outputs(small_scene, tmp_path):
    """A second run into the same folder starts from a new database and leaves no model of the first."""
    first = reconstruct(small_scene.images_dir, small_scene.keypoints, small_scene.matches, tmp_path, ONE_THREAD)
    assert first.stats.num_registered == 3
    (tmp_path / "sparse" / "7").mkdir()  # a model of some earlier run
    rng = np.random.default_rng(2)
    noise = {pair: rng.integers(0, 150, (10, 2)) for pair in small_scene.matches}
    second = reconstruct(small_scene.images_dir, small_scene.keypoints, noise, tmp_path, ONE_THREAD)
    assert second.stats.num_registered == 0 and not (tmp_path / "sparse").exists()
    with pycolmap.Database.open(second.database) as db:
        assert db.num_images() == 3 and db.num_inlier_matches() == 0


def test_report_compares_runs(scene, guessed, tmp_path):
    accuracy = pose_accuracy(guessed.poses, scene.ground_truth)
    # Two images left out of the second run's ground-truth registrations: they count as failures.
    partial = {name: pose for name, pose in list(guessed.poses.items())[:6]}
    runs = [
        Run("none", guessed, accuracy, match_time=3.25),
        Run("model", guessed, pose_accuracy(partial, scene.ground_truth), match_time=2.5),
        Run("no ground truth", guessed),
    ]
    json_path, md_path = write_report(runs, tmp_path)
    report = json.loads(json_path.read_text())
    assert [r["label"] for r in report["runs"]] == ["none", "model", "no ground truth"]
    second = report["runs"][1]["accuracy"]
    assert second["num_registered"] == 6 and second["rotation_within_deg"]["10"] == 0.75
    assert report["runs"][0]["match_time"] == 3.25 and "shares" in report["definitions"]
    table = md_path.read_text()
    assert "| none | 8/8 | " in table and "| 3.25 |" in table
    assert "| 100 | 100 | 100 | 100 | 100 |" in table and "| 75 | 75 | 75 | 75 | 75 |" in table
    assert "| no ground truth | 8/8 |" in table and table.count("–") >= 7
