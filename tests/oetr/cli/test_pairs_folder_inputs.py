"""``oetr pairs`` on hostile image folders and options: a --long-side that would enlarge images to gigabytes,
a sub-folder that cannot be listed, a file name that is not UTF-8, and symbolic links (files, folders, loops)."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

import oetr.cli.pairs
from oetr.cli.main import build_parser, main
from oetr.data.images import MAX_LONG_SIDE
from oetr.hloc.pair_lists import read_pairs
from oetr.pair_selection.retrieval import image_cells, shipped_trunk


def touch(path: Path) -> Path:
    """An empty file with an image's suffix: ``--exhaustive`` lists names and reads no image."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"")
    return path


def run_pairs(images: Path, out: Path, *how: str) -> int:
    return main(["pairs", "--images", str(images), "--out", str(out), *(how or ["--exhaustive"])])


def names_in(path: Path) -> set[str]:
    return {name for p in read_pairs(path).pairs for name in (p.name0, p.name1)}


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1, err
    return err


def test_a_long_side_above_the_bound_is_refused_before_any_image_is_read(tmp_path, monkeypatch, capsys):
    for name in ("a.png", "b.png"):
        cv2.imwrite(str(tmp_path / name), np.zeros((16, 16, 3), np.uint8))

    def no_reading(*_):
        raise AssertionError("images read with an unbounded --long-side")

    monkeypatch.setattr(oetr.cli.pairs, "_retrieval_scores", no_reading)
    assert run_pairs(tmp_path, tmp_path / "p.txt", "--retrieval", "1", "--long-side", "100000") == 2
    assert f"--long-side must be in [32, {MAX_LONG_SIDE}] px, got 100000" in one_error_line(capsys)
    assert not (tmp_path / "p.txt").exists()


def test_the_long_side_bound_and_the_no_enlarging_rule_are_in_the_help():
    pairs = build_parser()._subparsers._group_actions[0].choices["pairs"]
    help_text = " ".join(pairs.format_help().split())
    assert f"at most {MAX_LONG_SIDE}; smaller images are not enlarged" in help_text


def test_retrieval_never_enlarges_an_image():
    trunk = shipped_trunk()
    small = np.random.default_rng(0).integers(0, 255, (48, 64, 3), np.uint8)
    assert image_cells(trunk, small, long_side=640).shape == (6 * 8, 64)  # its own 8x8 cells, not 60 x 80
    assert image_cells(trunk, small, long_side=32).shape == (3 * 4, 64)  # shrinking still happens


def test_a_folder_that_cannot_be_listed_is_an_error_naming_it(tmp_path, monkeypatch, capsys):
    images = tmp_path / "images"
    for name in ("a.png", "b.png", "locked/c.png"):
        touch(images / name)
    real_scandir = os.scandir

    def scandir(path):  # what a folder without read permission does (the tests may run as root, where chmod won't)
        if Path(path) == images / "locked":
            raise PermissionError(13, "Permission denied", str(path))
        return real_scandir(path)

    monkeypatch.setattr(os, "scandir", scandir)
    assert run_pairs(images, tmp_path / "p.txt") == 2
    err = one_error_line(capsys)
    assert f"{images / 'locked'}: cannot list the folder (Permission denied): its images would be left out" in err
    assert not (tmp_path / "p.txt").exists()


def test_a_name_that_is_not_utf8_is_named_with_what_to_do(tmp_path, capsys):
    images = tmp_path / "images"
    touch(images / "a.png")
    os.close(os.open(os.fsencode(images) + b"/caf\xe9.png", os.O_CREAT | os.O_WRONLY))
    assert run_pairs(images, tmp_path / "p.txt") == 2
    err = one_error_line(capsys)
    assert f"{images}/caf\\xe9.png: a name that is not valid UTF-8 (a pairs file is UTF-8 text); rename it" in err
    assert not (tmp_path / "p.txt").exists()


def test_a_name_with_white_space_says_what_to_do(tmp_path, capsys):
    touch(tmp_path / "images" / "a.png")
    touch(tmp_path / "images" / "my photo.png")
    assert run_pairs(tmp_path / "images", tmp_path / "p.txt") == 2
    assert "my photo.png: white space in a name (hloc's pairs files split lines on it); rename it" in one_error_line(
        capsys
    )


@pytest.fixture
def linked(tmp_path) -> Path:
    """``images/`` with a real image, a file link and a folder link to images outside it, a link loop to its
    own root and a second link to the linked folder."""
    images, outside = tmp_path / "images", tmp_path / "outside"
    touch(images / "a.png")
    touch(images / "sub" / "b.png")
    touch(outside / "c.png")
    touch(outside / "deeper" / "d.png")
    (images / "file-link.png").symlink_to(outside / "c.png")
    (images / "folder-link").symlink_to(outside)
    (images / "sub" / "loop").symlink_to("..")  # sub/loop/sub/loop/... : listed once
    (images / "zz-again").symlink_to(outside)  # the same folder again
    return images


def test_links_are_followed_and_named_by_their_own_path(linked, tmp_path, capsys):
    out = tmp_path / "pairs.txt"
    assert run_pairs(linked, out) == 0
    expected = {"a.png", "sub/b.png", "file-link.png", "folder-link/c.png", "folder-link/deeper/d.png"}
    assert names_in(out) == expected
    printed = capsys.readouterr().out
    assert "wrote 10 pairs of 5 images" in printed
    assert "2 folder link(s) to a folder listed already, not followed (sub/loop, zz-again)" in printed


def test_a_link_to_itself_loops_without_hanging(tmp_path, capsys):
    images = tmp_path / "images"
    touch(images / "a.png")
    touch(images / "b.png")
    (images / "deep").mkdir()
    (images / "deep" / "up").symlink_to(images)  # an absolute link to an ancestor
    (images / "deep" / "down").symlink_to(images / "deep")  # a link to its own folder
    assert run_pairs(images, tmp_path / "p.txt") == 0
    assert names_in(tmp_path / "p.txt") == {"a.png", "b.png"}
    assert "2 folder link(s) to a folder listed already, not followed (deep/down, deep/up)" in capsys.readouterr().out


@pytest.mark.parametrize("target", ["missing.png", "self-loop.png"])
def test_a_link_to_nothing_is_an_error_naming_it(tmp_path, capsys, target):
    images = tmp_path / "images"
    touch(images / "a.png")
    touch(images / "b.png")
    (images / "self-loop.png").symlink_to(target)  # a missing target, or the link itself
    assert run_pairs(images, tmp_path / "p.txt") == 2
    assert f"{images / 'self-loop.png'}: a symbolic link to nothing ({target}); mend or remove it" in one_error_line(
        capsys
    )


@pytest.mark.parametrize("command", ["pairs", "match", "reconstruct"])
def test_the_link_rule_is_in_the_help(command):
    parser = build_parser()._subparsers._group_actions[0].choices[command]
    help_text = " ".join(parser.format_help().split())
    assert "Symbolic links inside --images are followed, files and folders alike" in help_text
