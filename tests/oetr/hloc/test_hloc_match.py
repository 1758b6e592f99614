"""``oetr pairs`` and ``oetr match`` end to end on synthetic images of known geometry, and their
one-line errors on bad input.

The images are windows of one flat texture at zooms 1 to 2.5, resized to 320x240: a pixel ``p``
(COLMAP convention) of a view with window corner ``o`` and zoom ``f`` shows texture point ``o + f p``,
so every match can be checked exactly.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from matching_pairs import texture

from oetr.cli.main import main
from oetr.hloc.io import list_images, read_colmap_keypoints, read_keypoints, read_matches
from oetr.hloc.pair_lists import read_pairs

SIZE = (320, 240)
VIEWS = {"a.png": (100, 100, 2.0), "b.png": (300, 250, 1.5), "d.png": (200, 150, 2.5), "sub/c.png": (350, 300, 1.0)}


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    folder = tmp_path_factory.mktemp("views")
    tex = texture(np.random.default_rng(0), 1024)
    for name, (x0, y0, f) in VIEWS.items():
        window = tex[y0 : y0 + round(SIZE[1] * f), x0 : x0 + round(SIZE[0] * f)]
        (folder / name).parent.mkdir(exist_ok=True)
        cv2.imwrite(str(folder / name), cv2.resize(window, SIZE, interpolation=cv2.INTER_AREA)[..., ::-1])
    (folder / ".hidden.png").write_bytes(b"not listed")
    (folder / "notes.txt").write_text("not an image")
    return folder


def _texture_xy(name: str, xy: np.ndarray) -> np.ndarray:
    x0, y0, f = VIEWS[name]
    return xy * f + (x0, y0)


def _pairs(images, tmp_path, *how: str) -> list[tuple[str, str]]:
    assert main(["pairs", "--images", str(images), "--out", str(tmp_path / "pairs.txt"), *how]) == 0
    lines = (tmp_path / "pairs.txt").read_text().splitlines()
    assert all(len(line.split()) == 2 for line in lines)  # nothing but "name0 name1" (hloc reads no comments)
    return [tuple(line.split()) for line in lines]


def test_pairs_exhaustive_and_sequential(images, tmp_path, capsys):
    names = sorted(VIEWS)  # a.png b.png d.png sub/c.png
    exhaustive = _pairs(images, tmp_path, "--exhaustive")
    assert len(exhaustive) == 6 and {frozenset(p) for p in exhaustive} == {
        frozenset((a, b)) for i, a in enumerate(names) for b in names[i + 1 :]
    }
    assert "wrote 6 pairs of 4 images" in capsys.readouterr().out
    assert _pairs(images, tmp_path, "--sequential", "1") == [
        (names[0], names[1]),
        (names[1], names[2]),
        (names[2], names[3]),
    ]
    assert len(_pairs(images, tmp_path, "--sequential", "2")) == 5
    assert _pairs(images, tmp_path, "--sequential", "10") == exhaustive


@pytest.mark.parametrize("overlap", ["none", "matches"])
def test_match_writes_hloc_files_whose_matches_are_right(images, tmp_path, overlap, capsys):
    _pairs(images, tmp_path, "--exhaustive")
    out = tmp_path / "out"
    args = ["match", "--images", str(images), "--pairs", str(tmp_path / "pairs.txt"), "--out", str(out)]
    assert main([*args, "--overlap", overlap, "--matcher", "sift", "-q"]) == 0
    printed = capsys.readouterr().out
    assert "matched 6 pairs" in printed and "wrote features.h5, matches.h5 and summary.json" in printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["pairs"] == 6 and summary["settings"]["overlap"] == overlap
    # Observed: 6 plain pairs with none; 6 guided ones with matches (the first pass finds every overlap).
    assert summary["paths"]["plain" if overlap == "none" else "guided"] >= 5
    features, matches = out / "features.h5", out / "matches.h5"
    assert list_images(features) == sorted(VIEWS)
    used = {name: set() for name in VIEWS}
    for pair in read_pairs(tmp_path / "pairs.txt").pairs:
        name0, name1 = pair.name0, pair.name1
        m, scores = read_matches(matches, name0, name1)
        kpts0, kpts1 = read_colmap_keypoints(features, name0), read_colmap_keypoints(features, name1)
        finer = min(VIEWS[name0][2], VIEWS[name1][2])  # error in pixels of the finer of the two views
        error = np.linalg.norm(_texture_xy(name0, kpts0[m[:, 0]]) - _texture_xy(name1, kpts1[m[:, 1]]), axis=1) / finer
        # Observed: 22-144 matches a pair, median error 0.05-0.21 px, 92-100 % under 2 px.
        assert len(m) >= 15 and np.median(error) < 0.5 and (error < 2).mean() > 0.85, (name0, name1)
        assert len(np.unique(m[:, 0])) == len(m) == len(np.unique(m[:, 1])) == len(scores)  # one-to-one
        used[name0] |= set(m[:, 0].tolist())
        used[name1] |= set(m[:, 1].tolist())
    for name, indices in used.items():  # every stored keypoint takes part in a match
        n = len(read_keypoints(features, name))
        assert indices == set(range(n)) and summary["keypoints"]["per_image"][name] == n


def test_match_guided_by_the_shipped_model(images, tmp_path):
    (tmp_path / "pairs.txt").write_text("a.png d.png\n")
    out = tmp_path / "out"
    args = ["match", "--images", str(images), "--pairs", str(tmp_path / "pairs.txt"), "--out", str(out), "-q"]
    assert main(args) == 0  # --overlap model with the shipped network is the default
    summary = json.loads((out / "summary.json").read_text())
    assert summary["settings"]["checkpoint"] == "shipped lite"
    # Checked guidance (the default): plain matching verifies enough inliers, so no boxes are needed.
    pair = summary["per_pair"][0]
    assert pair["path"] == "kept-plain-enough" and pair["boxes"] == [None, None]
    assert pair["verified"]["plain"]["inliers"] >= 100 and "verified inliers" in pair["reason"]
    assert main([*args, "--plain-enough", "0"]) == 0  # always compare both
    summary = json.loads((out / "summary.json").read_text())
    pair = summary["per_pair"][0]
    assert pair["boxes"][0] is not None and summary["matches"]["total"] >= 20
    assert pair["path"] in ("guided", "fallback-plain-verified-better", "fallback-boxes-cover-images"), pair


def test_comments_blank_lines_and_repeated_pairs(images, tmp_path):
    (tmp_path / "pairs.txt").write_text("# overlapping views\n\na.png b.png\n  # indented comment\nb.png a.png\n")
    out = tmp_path / "out"
    args = ["match", "--images", str(images), "--pairs", str(tmp_path / "pairs.txt"), "--out", str(out)]
    assert main([*args, "--overlap", "none", "-q"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["pairs"] == 1 and summary["duplicate_lines"] == [5]
    assert read_matches(out / "matches.h5", "b.png", "a.png")[0].shape[0] == summary["matches"]["total"] > 0


def test_bad_input_is_one_line_naming_the_file_and_line(images, tmp_path, capsys):
    (tmp_path / "broken.png").write_bytes(b"\x89PNG not really")
    good = (images / "a.png").read_bytes()
    (tmp_path / "truncated.png").write_bytes(good[: len(good) // 3])  # a valid header, then nothing
    for name in VIEWS:
        (tmp_path / name).parent.mkdir(exist_ok=True)
        (tmp_path / name).write_bytes((images / name).read_bytes())
    pairs = {
        "three.txt": "a.png b.png\na.png b.png d.png\n",
        "missing.txt": "a.png b.png\nb.png nope.png\n",
        "broken.txt": "# first\nbroken.png a.png\n",
        "truncated.txt": "a.png b.png\ntruncated.png a.png\n",
        "self.txt": "a.png a.png\n",
        "absolute.txt": "/etc/passwd a.png\n",
        "up.txt": "../a.png b.png\n",
        "empty.txt": "# nothing here\n",
    }
    for name, text in pairs.items():
        (tmp_path / name).write_text(text)
    runs = {
        "three.txt:2: expected 'name0 name1', got 3 fields": "three.txt",
        f"missing.txt:2: {tmp_path / 'nope.png'}: no such image file": "missing.txt",
        f"broken.txt:2: {tmp_path / 'broken.png'}: not a decodable image": "broken.txt",
        f"truncated.txt:2: {tmp_path / 'truncated.png'}: not a decodable image": "truncated.txt",
        "self.txt:1: pairs a.png with itself": "self.txt",
        "absolute.txt:1: /etc/passwd: not a relative path": "absolute.txt",
        "up.txt:1: ../a.png: not a relative path": "up.txt",
        "empty.txt: no pairs": "empty.txt",
        "nowhere.txt: cannot read the pairs file": "nowhere.txt",
    }
    for message, pairs_file in runs.items():
        args = ["match", "--images", str(tmp_path), "--pairs", str(tmp_path / pairs_file), "--overlap", "none"]
        assert main([*args, "--out", str(tmp_path / "out"), "-q"]) == 2, message
        err = capsys.readouterr().err
        assert err.startswith("error: ") and message in err and err.count("\n") == 1, err
    (tmp_path / "good.txt").write_text("a.png b.png\n")
    match = ["match", "--pairs", str(tmp_path / "good.txt"), "--out", str(tmp_path / "out"), "-q"]
    others = {
        "the images folder does not exist": ["--images", str(tmp_path / "none"), "--overlap", "none"],
        "only used by --overlap model": ["--images", str(tmp_path), "--overlap", "none", "--checkpoint", "c.pt"],
        "--merge-radius must lie in [0, 16] px, got -1": ["--images", str(tmp_path), "--merge-radius", "-1"],
        "--merge-radius must lie in [0, 16] px, got inf": ["--images", str(tmp_path), "--merge-radius", "inf"],
    }
    for message, args in others.items():
        assert main([*match, *args]) == 2, message
        err = capsys.readouterr().err
        assert err.startswith("error: ") and message in err and err.count("\n") == 1, err
    # Nothing is written on bad input (the truncated image, found while matching, leaves an empty folder).
    assert not [p for p in (tmp_path / "out").rglob("*") if p.is_file() and p.name != ".lock"]


def test_pairs_errors_are_one_line(images, tmp_path, capsys):
    one = tmp_path / "one"
    one.mkdir()
    (one / "only.png").write_bytes((images / "a.png").read_bytes())
    (tmp_path / "spaced").mkdir()
    (tmp_path / "spaced" / "my photo.png").write_bytes(b"")
    runs = {
        f"{one}: 1 image(s) found, a pair needs 2": ["--images", str(one), "--exhaustive"],
        f"{tmp_path / 'none'}: not a folder": ["--images", str(tmp_path / "none"), "--exhaustive"],
        "--sequential needs at least 1 neighbour": ["--images", str(images), "--sequential", "0"],
        "my photo.png: white space in a name": ["--images", str(tmp_path / "spaced"), "--exhaustive"],
        "cannot write the pairs file": ["--images", str(images), "--exhaustive", "--out", str(tmp_path / "no" / "p")],
    }
    for message, args in runs.items():
        out = [] if "--out" in args else ["--out", str(tmp_path / "pairs.txt")]
        assert main(["pairs", *args, *out]) == 2, message
        err = capsys.readouterr().err
        assert err.startswith("error: ") and message in err and err.count("\n") == 1, err
