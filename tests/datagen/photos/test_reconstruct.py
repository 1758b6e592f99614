"""``datagen reconstruct``: photo collections found, reconstructed, gated, laid out as workspaces that
``datagen build`` reads, resumed scene by scene, other settings refused."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from datagen.cli.main import main
from datagen.errors import BadInputError
from datagen.photos.collections import find_collections
from datagen.sources import open_source
from datagen.synth.generate import SynthSettings, write_synthetic


@pytest.fixture(scope="module")
def collections(tmp_path_factory):
    """A folder of two collections: ``synth000`` (8 rendered views at 960 px, the scene the guided
    reconstruction test registers) and ``tiny`` (one image: nothing to reconstruct)."""
    root = tmp_path_factory.mktemp("render")
    config = SynthSettings(
        scenes=1, views=8, long_side=960, seed=2, distance=(8.0, 12.0), supersample=1, photometric=0.0
    )
    write_synthetic(root, config, progress=False)
    photos = root / "Undistorted_SfM"
    (photos / "tiny").mkdir()
    cv2.imwrite(str(photos / "tiny" / "only.jpg"), np.full((40, 60, 3), 128, np.uint8))
    return photos


def test_collections_are_scene_folders_with_images(tmp_path):
    for name in ("a/images/x.jpg", "b/y.png", "c/notes.txt", ".hidden/z.jpg"):
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_bytes(b"")
    found = find_collections(tmp_path)
    assert found == {"a": tmp_path / "a" / "images", "b": tmp_path / "b"}
    assert find_collections(tmp_path / "a") == {"a": tmp_path / "a" / "images"}  # one collection
    (tmp_path / "bad name").mkdir()
    (tmp_path / "bad name" / "w.jpg").write_bytes(b"")
    with pytest.raises(BadInputError, match="a scene name must be letters"):
        find_collections(tmp_path)
    with pytest.raises(BadInputError, match="no photo collection here"):
        find_collections(tmp_path / "c")


def test_reconstruct_lays_out_workspaces_that_build_reads_and_resumes(collections, tmp_path, capsys, monkeypatch):
    out = tmp_path / "out"
    assert main(["-q", "reconstruct", "--photos", str(collections), "--out", str(out), "--mapping-trials", "1"]) == 0
    printed = capsys.readouterr().out
    assert "1 of 2 scenes passed the quality gate" in printed
    report = json.loads((out / "report.json").read_text())
    result = {r["scene"]: r for r in report["results"]}
    assert result["synth000"]["passed"] and result["synth000"]["registered"] == 8
    assert result["synth000"]["pairs"] == 28 and result["synth000"]["track_length"] > 2.5
    assert not result["tiny"]["passed"] and "1 image(s)" in result["tiny"]["failures"][0]
    assert "| synth000 | 8 | 8 (100%) |" in (out / "report.md").read_text()
    workspace = out / "workspaces" / "synth000"
    assert sorted(p.name for p in (workspace / "images").iterdir()) == sorted(
        p.name for p in (collections / "synth000" / "images").iterdir()
    )
    scene = open_source("colmap", out / "workspaces", depth="points").load_scene("synth000")
    assert len(scene.views) == 8 and all(v.camera.K[0, 1] == 0 for v in scene.views)  # undistorted: pinhole
    assert not (out / "workspaces" / "tiny").exists()

    # A second run reconstructs nothing again.
    import datagen.photos.run as run

    monkeypatch.setattr(run, "reconstruct_scene", lambda *a, **k: pytest.fail("a finished scene was redone"))
    assert main(["-q", "reconstruct", "--photos", str(collections), "--out", str(out), "--mapping-trials", "1"]) == 0
    assert json.loads((out / "report.json").read_text())["results"] == report["results"]

    # Other settings are refused, naming them; --overwrite starts again (the gate now fails every scene).
    gate = ["--min-points-per-image", "100000"]
    args = ["-q", "reconstruct", "--photos", str(collections), "--out", str(out), "--mapping-trials", "1", *gate]
    monkeypatch.undo()
    assert main(args) == 2
    assert "reconstructed with other settings (min_points_per_image)" in capsys.readouterr().err
    assert main([*args, "--overwrite", "--scenes", "synth000"]) == 2
    report = json.loads((out / "report.json").read_text())
    assert report["passed"] == 0 and "points per image < 100000" in report["failed"]["synth000"][0]
    assert not workspace.exists()


def test_bad_settings_and_unknown_scenes_are_one_line(collections, tmp_path, capsys):
    base = ["reconstruct", "--photos", str(collections), "--out", str(tmp_path / "o")]
    assert main([*base, "--min-registered", "2"]) == 2
    assert "error: reconstruct settings: min-registered is a share of the images" in capsys.readouterr().err
    assert main([*base, "--scenes", "nowhere"]) == 2
    assert "no collection named nowhere" in capsys.readouterr().err


def test_ray_executor_reconstructs_the_same_scenes(collections, tmp_path):
    """Scenes as tasks of a local Ray instance (started and stopped by the run): the same results as here."""
    ray = pytest.importorskip("ray")
    import logging
    import shutil
    import tempfile
    from pathlib import Path

    from datagen.photos.config import SfMSettings
    from datagen.photos.run import run_reconstruct

    config = SfMSettings(photos=str(collections), mapping_trials=1)
    here = run_reconstruct(config, tmp_path / "here", progress=False)
    temp = Path(tempfile.mkdtemp(prefix="oetr-ray-", dir="/tmp"))  # Ray's sockets want a short path
    ray.init(num_cpus=2, include_dashboard=False, _temp_dir=str(temp / "ray"), logging_level=logging.ERROR)
    try:
        remote = run_reconstruct(config, tmp_path / "ray", executor="ray", progress=False)
    finally:
        ray.shutdown()
        shutil.rmtree(temp, ignore_errors=True)

    def stats(report):
        keys = ("scene", "images", "pairs", "registered", "passed")
        return [{k: r[k] for k in keys} for r in report["results"]]

    assert stats(remote) == stats(here) and remote["passed"] == 1
    assert (tmp_path / "ray" / "workspaces" / "synth000" / "sparse").is_dir()
