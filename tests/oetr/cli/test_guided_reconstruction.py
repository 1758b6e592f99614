"""The three commands of a guided reconstruction on a scene rendered by the project's own renderer:
``oetr pairs``, ``oetr match`` (SIFT, guided by a first matching pass; keypoints detected once per image,
the default, and in each pair's crops) and ``oetr reconstruct`` (the rendered intrinsics given, ``--cameras``)
register every image, and the recovered cameras match the rendered ones after a similarity alignment."""

from __future__ import annotations

import json

import pytest

from datagen.sources import open_source
from datagen.synth.generate import SynthSettings, write_synthetic
from oetr.cli.main import main
from oetr.sfm import pose_accuracy
from oetr.sfm.stats import registered_poses

VIEWS = 8


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """One synthetic scene of eight views at 960 px, cameras 8 to 12 units from the scene's focus, no
    exposure change: its image folder, ``{name: (Camera, cam_from_world)}`` and a cameras file of the
    rendered intrinsics. The scene is at the edge of what SIFT chains into tracks. At 480 px no mode can
    reconstruct it: its procedural textures give SIFT 110 to 123 keypoints per image, no pair more than
    81 matches, and COLMAP's mapper finds no initial pair (plain matching fails the same way). Cameras 6
    to 10 units away with exposure changes registered 2 of 8 images, with plain matching too, whatever
    the OpenCV, pycolmap, open3d, numpy or Pillow version. Without the intrinsics, self-calibration
    dominates the pose errors (1.2 to 1.6 degrees for every camera, plain matching included)."""
    root = tmp_path_factory.mktemp("render")
    config = SynthSettings(
        scenes=1, views=VIEWS, long_side=960, seed=2, distance=(8.0, 12.0), supersample=1, photometric=0.0
    )
    write_synthetic(root, config, progress=False)
    scene = open_source("synthetic", root).load_scene("synth000")
    images = scene.views[0].image_path.parent
    truth = {v.image_path.relative_to(images).as_posix(): (v.camera, v.cam_from_world) for v in scene.views}
    cameras = root / "cameras.txt"
    cameras.write_text(
        "".join(
            f"{n} PINHOLE {c.width} {c.height} {' '.join(map(str, c.pinhole_params))}\n" for n, (c, _) in truth.items()
        )
    )
    return images, truth, cameras


@pytest.mark.parametrize("keypoints", ["per-image", "per-pair"])
def test_match_then_reconstruct_registers_all_and_recovers_the_cameras(rendered, tmp_path, capsys, keypoints):
    import pycolmap

    images, truth, cameras = rendered
    pairs, matches, model = tmp_path / "pairs.txt", tmp_path / "match", tmp_path / "sfm"
    assert main(["pairs", "--images", str(images), "--out", str(pairs), "--exhaustive"]) == 0
    match = ["match", "--images", str(images), "--pairs", str(pairs), "--out", str(matches), "-q"]
    flags = ["--overlap", "matches", "--matcher", "sift", "--max-keypoints", "2048", "--keypoints", keypoints]
    assert main([*match, *flags]) == 0
    reconstruct = ["reconstruct", "--images", str(images), "--matches", str(matches), "--out", str(model)]
    assert (
        main([*reconstruct, "--cameras", str(cameras), "--threads", "1"]) == 0
    )  # one thread: the same model every run
    printed = capsys.readouterr().out
    assert f"registered {VIEWS} of {VIEWS} images" in printed

    result = json.loads((model / "reconstruction.json").read_text())
    assert result["stats"]["num_registered"] == VIEWS and result["num_pairs"] == VIEWS * (VIEWS - 1) // 2
    assert result["stats"]["mean_reprojection_error"] < 1.5
    poses = registered_poses(pycolmap.Reconstruction(str(model / "sparse" / "0")))
    accuracy = pose_accuracy(poses, truth)
    assert accuracy.num_registered == VIEWS
    assert max(accuracy.rotation_errors.values()) < 1.0, accuracy.rotation_errors  # degrees
    worst = max(accuracy.position_errors.values())
    assert worst < 0.02 * accuracy.scene_extent, (worst, accuracy.scene_extent)


def test_reconstruct_names_missing_match_files(rendered, tmp_path, capsys):
    images, _, _ = rendered
    assert main(["reconstruct", "--images", str(images), "--matches", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    expected = f"error: {tmp_path / 'features.h5'}: not found (run oetr match --out {tmp_path} first)"
    assert capsys.readouterr().err.strip() == expected


def test_reconstruct_refuses_an_unknown_camera_model(rendered, tmp_path, capsys):
    images, _, _ = rendered
    args = ["reconstruct", "--images", str(images), "--matches", str(tmp_path), "--out", str(tmp_path / "o")]
    assert main([*args, "--camera-model", "FOO"]) == 2
    expected = "error: --camera-model FOO: not a COLMAP camera model; one of SIMPLE_PINHOLE, PINHOLE"
    assert capsys.readouterr().err.startswith(expected)
