"""``oetr predict``'s sizes are bounded before anything is allocated, and an image the network cannot see is
refused naming its file, in one line with exit status 2."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from oetr.cli.common import MIN_LONG_SIDE
from oetr.cli.main import build_parser, main
from oetr.data.images import DECODER_MAX_PIXELS, MAX_LONG_SIDE
from oetr.model.config import INT_LIMITS


def one_error_line(capsys) -> str:
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.startswith("error: ") and captured.err.count("\n") == 1, captured
    return captured.err


def test_the_long_side_bound_is_the_checkpoint_configs():
    """A checkpoint may ask for no other long side than a flag: the shared bounds are the config's."""
    assert INT_LIMITS["long_side"] == (MIN_LONG_SIDE, MAX_LONG_SIDE) == (32, 8192)


@pytest.mark.parametrize("command", ["predict", "box-report"])
def test_the_help_states_the_long_side_bound(command, capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args([command, "--help"])
    assert f"{MIN_LONG_SIDE}..{MAX_LONG_SIDE} px" in " ".join(capsys.readouterr().out.split())


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--long-side", "0"], "--long-side must be in 32..8192 px, got 0"),
        (["--long-side", str(MAX_LONG_SIDE + 1)], "--long-side must be in 32..8192 px, got 8193"),
        (["--max-pixels", "0"], "--max-pixels must be in 1..1,073,741,824"),
        (["--max-pixels", str(DECODER_MAX_PIXELS + 1)], f"--max-pixels must be in 1..{DECODER_MAX_PIXELS:,}"),
    ],
)
def test_sizes_out_of_bounds_are_refused_before_anything_is_read(tmp_path, capsys, flags, message):
    """The image files do not exist: the flag is refused first."""
    assert main(["predict", str(tmp_path / "a.png"), str(tmp_path / "b.png"), *flags]) == 2
    assert one_error_line(capsys).startswith(f"error: {message}")


@pytest.mark.parametrize("size", [(1, 1), (3, 100_000), (100_000, 3), (40, 4000)])
@pytest.mark.parametrize("which", [0, 1])
def test_an_image_the_network_cannot_see_is_named(tmp_path, capsys, size, which):
    """Too small, or so elongated that resized to the long side its short side falls under the stride (the
    shipped model: 384 px, 32 px); the file named is the one at fault, the other being a good image."""
    w, h = size
    good, bad = tmp_path / "good.png", tmp_path / f"bad_{w}x{h}.png"
    assert cv2.imwrite(str(good), np.random.default_rng(0).integers(0, 255, (96, 128, 3), np.uint8))
    assert cv2.imwrite(str(bad), np.zeros((h, w, 3), np.uint8))
    images = [str(good), str(good)]
    images[which] = str(bad)
    assert main(["predict", *images]) == 2
    assert one_error_line(capsys).startswith(f"error: {bad}: image is {w}x{h}: ")


@pytest.mark.parametrize(
    ("command", "flags", "message"),
    [
        ("evaluate", ["--long-side", "100000"], "--long-side must be in 8..8192 px or native, got 100000"),
        ("evaluate", ["--matches-long-side", "100000"], "--matches-long-side must be in 32..8192 px"),
        ("evaluate", ["--max-pixels", str(DECODER_MAX_PIXELS + 1)], "--max-pixels must be in 1..1,073,741,824"),
        ("match", ["--long-side", "100000"], "--long-side must be in 8..8192 px or native, got 100000"),
        ("match", ["--max-pixels", str(DECODER_MAX_PIXELS + 1)], "--max-pixels must be in 1..1,073,741,824"),
    ],
)
def test_matching_sizes_are_bounded(tmp_path, capsys, command, flags, message):
    """``oetr evaluate`` and ``match`` refuse sizes above their bounds before reading anything."""
    (tmp_path / "pairs.txt").write_text("a.png b.png\n")
    inputs = {
        "evaluate": ["--shards", str(tmp_path / "none.tar")],
        "match": ["--pairs", str(tmp_path / "pairs.txt"), "--images", str(tmp_path)],
    }
    assert main([command, *inputs[command], "--out", str(tmp_path / "o"), *flags]) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1].startswith(f"error: {message}")
