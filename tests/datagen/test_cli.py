"""The ``datagen`` command line: synth and inspect end to end, and one-line errors."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from datagen.cli.main import main
from datagen.io import read_image
from datagen.sources import open_source
from datagen.synth.generate import SynthSettings, write_synthetic


def test_synth_then_inspect(tmp_path, capsys):
    out = tmp_path / "syn"
    assert main(["-q", "synth", "--out", str(out), "--scenes", "1", "--views", "3", "--long-side", "96"]) == 0
    assert (
        main(
            [
                "inspect",
                "--source",
                "synthetic",
                "--root",
                str(out),
                "--check",
                "all",
                "--json",
                str(tmp_path / "r.json"),
                "--preview",
                str(tmp_path / "p.png"),
            ]
        )
        == 0
    )
    printed = capsys.readouterr().out
    assert "synth000" in printed and "1 scene(s), 3 views" in printed
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["scenes"][0]["views"] == 3 and report["scenes"][0]["with_depth"] == 3
    sheet = read_image(tmp_path / "p.png")
    assert sheet.ndim == 3 and sheet.std() > 0


def test_synth_with_photo_textures(tmp_path):
    """Green photos (and an unreadable file, skipped): the surfaces of the rendered views are green,
    those of a run without ``--textures`` are not."""
    import cv2

    photos = tmp_path / "photos"
    photos.mkdir()
    for i in range(3):
        photo = np.zeros((60, 80, 3), np.uint8)
        photo[..., 1] = 200 + 20 * i  # BGR: green only
        photo[::7, :, 1] = 90  # some structure
        cv2.imwrite(str(photos / f"{i}.jpg"), photo)
    (photos / "broken.jpg").write_bytes(b"nope")

    def green_share(textures: list[str]) -> list[float]:
        out = tmp_path / ("textured" if textures else "procedural")
        args = ["-q", "synth", "--out", str(out), "--scenes", "1", "--views", "2", "--long-side", "64", *textures]
        assert main(args) == 0
        images = sorted((out / "Undistorted_SfM" / "synth000" / "images").glob("*.jpg"))
        assert len(images) == 2
        rgb = [read_image(path).astype(int) for path in images]
        return [float((x[..., 1] > 2 * np.maximum(x[..., 0], x[..., 2]) + 10).mean()) for x in rgb]

    # Observed: 0.96 and 1.0 of the pixels green with the photos, none without.
    assert min(green_share(["--textures", str(photos)])) > 0.8
    assert max(green_share([])) < 0.2


def test_inspect_counts_bad_scenes_and_views(synthetic_root, tmp_path, capsys):
    root = tmp_path / "md"
    shutil.copytree(synthetic_root, root)
    first = sorted((root / "Undistorted_SfM" / "synth000" / "images").iterdir())[0]
    data = first.read_bytes()
    first.write_bytes(data[: len(data) // 3])  # truncated JPEG
    for image in (root / "Undistorted_SfM" / "synth001" / "images").iterdir():
        image.unlink()  # a scene with no usable view
    assert (
        main(
            [
                "inspect",
                "--source",
                "megadepth",
                "--root",
                str(root),
                "--check",
                "all",
                "--json",
                str(tmp_path / "r.json"),
            ]
        )
        == 0
    )
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["skipped_scenes"] == {"empty-scene": 1}
    assert report["scenes"][0]["skipped"] == {"truncated-jpeg": 1}
    assert "1 scene(s) skipped" in capsys.readouterr().out


def test_bad_input_is_one_line_and_status_2(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "datagen.cli.main", "inspect", "--source", "colmap", "--root", str(tmp_path / "nope")],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        f"error: {tmp_path / 'nope'}: COLMAP workspace does not exist or is not a folder"
    ]


def test_console_script_writes_what_write_synthetic_writes(tmp_path):
    """The installed ``datagen`` script runs the CLI: its flags reach the writer, which writes the files
    :func:`write_synthetic` writes for the same settings."""
    datagen = Path(sys.executable).parent / "datagen"  # installed beside the interpreter running the tests
    assert datagen.is_file(), "the datagen console script is not installed"
    flags = ["--scenes", "1", "--views", "2", "--seed", "5", "--long-side", "64", "--supersample", "1"]
    result = subprocess.run([str(datagen), "-q", "synth", "--out", str(tmp_path / "cli"), *flags], capture_output=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.decode().startswith(f"1 synthetic scenes in {tmp_path / 'cli'} (MegaDepth layout)")
    config = SynthSettings(scenes=1, views=2, seed=5, long_side=64, supersample=1)
    write_synthetic(tmp_path / "api", config, progress=False)
    images = {run: sorted((tmp_path / run).rglob("*.jpg")) for run in ("cli", "api")}
    assert len(images["cli"]) == 2 and all(max(read_image(path).shape[:2]) == 64 for path in images["cli"])
    assert [path.read_bytes() for path in images["cli"]] == [path.read_bytes() for path in images["api"]]


def test_pipeline_settings(tmp_path, monkeypatch, capsys):
    (tmp_path / "pipelines.yaml").write_text(
        "tiny:\n  source: synthetic\n  root: syn\n  synth: {scenes: 1, views: 2, long_side: 64}\n"
    )
    monkeypatch.chdir(tmp_path)
    assert main(["-q", "synth", "--pipeline", "tiny"]) == 0
    assert main(["inspect", "--pipeline", "tiny"]) == 0
    assert "1 scene(s), 2 views" in capsys.readouterr().out
    assert main(["inspect", "--pipeline", "nope"]) == 2


def test_unknown_build_settings_of_a_pipeline_are_one_clear_error(tmp_path, monkeypatch, capsys):
    (tmp_path / "pipelines.yaml").write_text(
        "tiny:\n  source: synthetic\n  root: syn\n  out: out\n  build: {pairs_per_scen: 4}\n"
    )
    monkeypatch.chdir(tmp_path)
    assert main(["build", "--pipeline", "tiny"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pipelines.yaml" in err[0] and "unknown build settings pairs_per_scen" in err[0]


def test_hidden_leftover_folders_are_not_scenes(tmp_path):
    root = tmp_path / "syn"
    write_synthetic(root, SynthSettings(scenes=1, views=2, long_side=64), progress=False)
    (root / "Undistorted_SfM" / ".synth001.tmp").mkdir()  # what an interrupted `datagen synth` leaves
    assert open_source("synthetic", root).scene_ids() == ["synth000"]
