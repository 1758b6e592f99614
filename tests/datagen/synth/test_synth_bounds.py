"""Every ``datagen synth`` setting has bounds, checked before anything is rendered; out of them, the command
prints one line and exits with status 2."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from datagen.cli.main import main
from datagen.synth.generate import MAX_RENDER_SIDE, MAX_SCENE_PIXELS, SynthSettings

PIPELINES = Path(__file__).resolve().parents[3] / "pipelines.yaml"

OUT_OF_BOUNDS = {
    "scenes": [0, 1001, 2.5, True, "3"],
    "views": [1, 1001, None],
    "seed": [-1, 2**63],
    "long_side": [31, MAX_RENDER_SIDE + 1],
    "supersample": [0, 9],
    "points_per_view": [0, 10_001],
    "planar_share": [-0.1, 1.5, float("nan")],
    "appearance_share": [-0.1, float("inf")],
    "photometric": [-0.1, 1.0, 1e308],
    "max_tilt": [-1.0, 89.0, float("nan")],
    "distance": [(0.0, 10.0), (3.0, 41.0), (3.0, float("inf")), (10.0, 3.0), (3.0,), "3 24"],
    "planar_distance": [(1.0, float("inf")), (float("nan"), 2.0), (0.05, 2.0), (2.0, 1.0), (1.0, 9.0), (1, 2, 3)],
    "textures": [5],
}


@pytest.mark.parametrize(
    ("name", "value"), [(name, value) for name, values in OUT_OF_BOUNDS.items() for value in values]
)
def test_a_setting_out_of_its_bounds_is_refused_naming_it(name, value):
    with pytest.raises(ValueError, match=rf"^{name} must be"):
        SynthSettings(**{name: value})


def test_the_rays_of_a_view_and_the_depth_pixels_of_a_scene_are_bounded():
    """Each side within its bounds, their products still are: the colour rays of a view, and the depth
    maps a scene holds at once."""
    with pytest.raises(ValueError, match=rf"long_side x supersample must be at most {MAX_RENDER_SIDE} px"):
        SynthSettings(long_side=MAX_RENDER_SIDE, supersample=2)
    SynthSettings(long_side=MAX_RENDER_SIDE, supersample=1, views=MAX_SCENE_PIXELS // MAX_RENDER_SIDE**2)
    with pytest.raises(ValueError, match=r"views x long_side\^2 must be at most"):
        SynthSettings(long_side=MAX_RENDER_SIDE, supersample=1, views=MAX_SCENE_PIXELS // MAX_RENDER_SIDE**2 + 1)


def test_distances_are_read_as_pairs_of_floats():
    """A pipeline's ``[1, 4]`` is the flags' ``(1.0, 4.0)``: the same dataset."""
    settings = SynthSettings(planar_distance=[1, 4], distance=[3, 24])
    assert settings.planar_distance == (1.0, 4.0) and settings.distance == (3.0, 24.0)
    assert settings.same_as(SynthSettings(planar_distance=(1.0, 4.0)).to_json())


def test_the_defaults_and_the_shipped_pipelines_are_within_the_bounds():
    SynthSettings()
    sections = [p["synth"] for p in yaml.safe_load(PIPELINES.read_text()).values() if p.get("synth")]
    assert sections
    for section in sections:
        SynthSettings(**section)


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--planar-distance", "1", "inf"], "synth settings: planar_distance must be (near, far) with 0.1 <= near"),
        (["--long-side", "100000"], "synth settings: long_side must be an integer in 32..4096, got 100000"),
        (["--views", "100000"], "synth settings: views must be an integer in 2..1000"),
        (["--scenes", "0"], "synth settings: scenes must be an integer in 1..1000, got 0"),
        (["--workers", "0"], "--workers must be in 1.."),
    ],
)
def test_the_command_refuses_in_one_line_with_status_2(tmp_path, capsys, flags, message):
    assert main(["-q", "synth", "--out", str(tmp_path / "out"), *flags]) == 2
    captured = capsys.readouterr()
    assert captured.err.startswith(f"error: {message}") and captured.err.count("\n") == 1, captured.err
    assert captured.out == "" and not (tmp_path / "out").exists()


def test_a_pipeline_out_of_bounds_and_no_out_folder_are_one_line_with_status_2(tmp_path, monkeypatch, capsys):
    (tmp_path / "pipelines.yaml").write_text(
        "far:\n  source: synthetic\n  root: syn\n  synth: {scenes: 1, planar_distance: [1, .inf]}\n"
    )
    monkeypatch.chdir(tmp_path)
    assert main(["-q", "synth", "--pipeline", "far"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: synth settings (pipeline 'far'): planar_distance must be") and err.count("\n") == 1
    assert main(["-q", "synth"]) == 2
    assert capsys.readouterr().err == "error: give --out DIR (or --pipeline NAME)\n"
    assert not (tmp_path / "syn").exists()


def test_a_build_and_an_inspection_with_settings_out_of_bounds_are_one_line(tmp_path, monkeypatch, capsys):
    """``datagen build``/``inspect --pipeline`` render through the synthetic source, which names its root."""
    (tmp_path / "pipelines.yaml").write_text(
        "far:\n  source: synthetic\n  root: syn\n  out: shards\n  synth: {scenes: 1, planar_distance: [1, .inf]}\n"
    )
    monkeypatch.chdir(tmp_path)
    for command in (["inspect", "--pipeline", "far"], ["build", "--pipeline", "far"]):
        assert main(["-q", *command]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: syn: synthetic scene settings: planar_distance must be"), err
        assert err.count("\n") == 1
    assert not (tmp_path / "syn").exists()


def test_a_command_line_without_a_source_is_one_line_with_status_2(capsys):
    assert main(["inspect"]) == 2
    assert capsys.readouterr().err == "error: give --source and --root, or --pipeline NAME\n"
