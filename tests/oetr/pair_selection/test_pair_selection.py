"""``oetr pairs --retrieval``, ``--covisibility`` and ``--overlap-score`` on data made here: tiny generated
images, a hand-written COLMAP text model, and a stand-in network whose boxes are known."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from oetr.cli.main import main
from oetr.hloc.pair_lists import read_pairs, top_pairs
from oetr.pair_selection.overlap import box_fraction, overlap_scores
from oetr.pair_selection.retrieval import global_descriptors, similarity

SIZE = 160  # px, side of the generated views


def texture(seed: int, blur: float) -> np.ndarray:
    """A 320 x 320 grey-level random texture (``uint8``), smoothed with a Gaussian of ``blur`` px."""
    noise = np.random.default_rng(seed).uniform(0, 255, (320, 320)).astype(np.float32)
    smooth = cv2.GaussianBlur(noise, (0, 0), blur)
    return cv2.normalize(smooth, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


@pytest.fixture(scope="module")
def two_places(tmp_path_factory) -> Path:
    """Six views, three of each of two textures (``a*``: fine grain, ``b*``: coarse), shifted crops of them."""
    folder = tmp_path_factory.mktemp("places")
    for place, (seed, blur) in {"a": (1, 2.0), "b": (2, 6.0)}.items():
        image = texture(seed, blur)
        for k, offset in enumerate((0, 40, 80)):
            crop = image[offset : offset + SIZE, offset : offset + SIZE]
            cv2.imwrite(str(folder / f"{place}{k}.png"), cv2.cvtColor(crop, cv2.COLOR_GRAY2BGR))
    return folder


def pairs_of(path: Path) -> list[tuple[str, str]]:
    return [(p.name0, p.name1) for p in read_pairs(path).pairs]


def test_top_pairs_are_each_images_best_once_in_a_fixed_order():
    names = ["a", "b", "c", "d"]
    scores = np.array([[0, 3, 2, 1], [3, 0, 1, 2], [2, 1, 0, -np.inf], [1, 2, -np.inf, 0]], float)
    assert top_pairs(names, scores, 1) == [("a", "b"), ("a", "c"), ("b", "d")]
    assert top_pairs(names, scores, 2) == [("a", "b"), ("a", "c"), ("b", "d"), ("b", "c"), ("a", "d")]
    # more partners than there are: every allowed pair, never the excluded c-d
    assert top_pairs(names, scores, 10) == [("a", "b"), ("a", "c"), ("a", "d"), ("b", "d"), ("b", "c")]
    ties = top_pairs(names, np.zeros((4, 4)), 1)  # ties go to the first name
    assert ties == [("a", "b"), ("a", "c"), ("a", "d")]
    with pytest.raises(ValueError, match="at least 1"):
        top_pairs(names, scores, 0)


def test_retrieval_pairs_views_of_the_same_place(two_places):
    names = sorted(p.name for p in two_places.iterdir())
    descriptors = global_descriptors(lambda n: cv2.imread(str(two_places / n)), names, long_side=SIZE)
    assert descriptors.shape == (6, 32 * 64)
    np.testing.assert_allclose(np.linalg.norm(descriptors, axis=1), 1.0, atol=1e-5)
    pairs = top_pairs(names, similarity(descriptors), 2)
    assert all(a[0] == b[0] for a, b in pairs), pairs  # a with a, b with b
    assert len(pairs) == 6


def test_retrieval_cli_is_deterministic_and_caps_n_at_the_other_images(two_places, tmp_path, capsys):
    first, second, every = tmp_path / "1.txt", tmp_path / "2.txt", tmp_path / "all.txt"
    for out, n in ((first, "2"), (second, "2"), (every, "9")):
        args = ["pairs", "--images", str(two_places), "--out", str(out), "--retrieval", n, "--long-side", str(SIZE)]
        assert main(args) == 0
    assert first.read_bytes() == second.read_bytes()
    assert all(a < b for a, b in pairs_of(first))  # unordered pairs, written in name order
    assert len(pairs_of(every)) == 6 * 5 // 2  # N beyond the other images: every pair once
    assert "wrote 15 pairs of 6 images" in capsys.readouterr().out


def write_model(folder: Path, names: list[str], tracks: list[list[int]]) -> Path:
    """A COLMAP text model of ``names`` (identity rotations, one pinhole camera) and one 3D point per track
    (1-based image ids): observation ``k`` of every image sees point ``k + 1`` or nothing."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "cameras.txt").write_text("1 PINHOLE 64 48 50 50 32 24\n")
    lines = []
    for image_id, name in enumerate(names, start=1):
        lines.append(f"{image_id} 1 0 0 0 {image_id} 0 0 1 {name}")
        lines.append(" ".join(f"{k} {k} {k + 1 if image_id in t else -1}" for k, t in enumerate(tracks)))
    (folder / "images.txt").write_text("\n".join(lines) + "\n")
    points = [f"{k + 1} 0 0 5 255 255 255 0.5 " + " ".join(f"{i} {k}" for i in track) for k, track in enumerate(tracks)]
    (folder / "points3D.txt").write_text("\n".join(points) + "\n")
    return folder


@pytest.fixture
def covisible(tmp_path) -> tuple[Path, Path]:
    """Images a..d (plain grey files) and a model where a-b share 3 points, a-c 2, b-c 1, d none."""
    images = tmp_path / "images"
    images.mkdir()
    for name in "abcd":
        cv2.imwrite(str(images / f"{name}.png"), np.full((48, 64, 3), 128, np.uint8))
    tracks = [[1, 2], [1, 2], [1, 2, 3], [1, 3]]
    return images, write_model(tmp_path / "model", [f"{n}.png" for n in "abcd"], tracks)


def test_covisibility_pairs_each_image_with_those_sharing_most_points(covisible, tmp_path):
    images, model = covisible
    out = tmp_path / "pairs.txt"
    args = ["pairs", "--images", str(images), "--out", str(out), "--model", str(model), "--covisibility"]
    assert main([*args, "1"]) == 0
    assert pairs_of(out) == [("a.png", "b.png"), ("a.png", "c.png")]  # c's best is a; d shares nothing
    assert main([*args, "5"]) == 0
    assert pairs_of(out) == [("a.png", "b.png"), ("a.png", "c.png"), ("b.png", "c.png")]


@pytest.mark.parametrize(
    "case, expected",
    [
        ("missing", "model-missing: no such model folder"),
        ("not a model", "images: no COLMAP model here (cameras.bin/images.bin or .txt)"),
        ("broken", "broken/cameras.bin: truncated or corrupt COLMAP model file"),
        ("truncated", "points3D.bin: truncated or corrupt COLMAP model file (the file ends at byte"),
        ("other images", "model: 1 of its images are not in"),
        ("zero", "--covisibility needs at least 1 neighbour, got 0"),
        ("no model flag", "--covisibility and --model go together"),
    ],
)
def test_covisibility_bad_inputs_are_one_line_errors(covisible, tmp_path, capsys, case, expected):
    images, model = covisible
    n, where = "1", model
    if case == "missing":
        where = tmp_path / "model-missing"
    elif case == "not a model":
        where = images
    elif case == "broken":
        where = tmp_path / "broken"
        where.mkdir()
        for f in ("cameras", "images", "points3D"):
            (where / f"{f}.bin").write_bytes(b"\x07not a model")
    elif case == "truncated":  # a binary model whose points3D.bin was cut: checked before pycolmap reads it
        from oetr.utils.colmap import pycolmap

        where = tmp_path / "binary"
        where.mkdir()
        pycolmap.Reconstruction(model).write_binary(where)
        points = where / "points3D.bin"
        points.write_bytes(points.read_bytes()[:-9])
    elif case == "other images":
        where = write_model(tmp_path / "other" / "model", ["a.png", "e.png"], [[1, 2]])
    elif case == "zero":
        n = "0"
    args = ["pairs", "--images", str(images), "--out", str(tmp_path / "p.txt"), "--covisibility", n]
    if case != "no model flag":
        args += ["--model", str(where)]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expected in err[0], err


class KnownBoxes:
    """A stand-in for the network: the boxes of each pair are set by the test. Images are told apart by their
    constant grey level (their index); every box is a square of ``side`` px in the top-left corner."""

    class conf:  # noqa: N801 (mirrors OETR.conf)
        long_side = 64

    def __init__(self, sides: dict[tuple[int, int], tuple[float, float]]):
        self.sides, self.calls = sides, 0

    def predict(self, image0, image1, color="bgr", threads=None):
        self.calls += 1
        i, j = int(image0[0, 0, 0]), int(image1[0, 0, 0])
        s0, s1 = self.sides[(i, j)] if (i, j) in self.sides else self.sides[(j, i)][::-1]
        return {"box0": np.array([0, 0, s0, s0], float), "box1": np.array([0, 0, s1, s1], float)}


def test_overlap_scores_rank_pairs_by_the_smaller_box_fraction():
    names = ["a", "b", "c", "d"]
    images = {n: np.full((64, 64, 3), i, np.uint8) for i, n in enumerate(names)}
    # a-b: both boxes half the side (a quarter of each image); a-c: one whole image but a sliver of the other;
    # a-d: three quarters of the side in both; b-c, c-d: not candidates
    model = KnownBoxes({(0, 1): (32, 32), (0, 2): (64, 8), (0, 3): (48, 48), (1, 3): (16, 64)})
    candidates = [("a", "b"), ("a", "c"), ("a", "d"), ("b", "d")]
    scores = overlap_scores(model, images.__getitem__, names, candidates)
    assert model.calls == len(candidates)
    np.testing.assert_allclose(scores, scores.T)
    assert scores[0, 3] == pytest.approx(0.75**2) and scores[0, 1] == pytest.approx(0.25)
    assert scores[0, 2] == pytest.approx((8 / 64) ** 2) and scores[1, 3] == pytest.approx(1 / 16)
    assert np.isneginf(scores[1, 2]) and np.isneginf(scores[2, 3])
    # each image's best: a-d (a), a-b (b), a-c (c: its only candidate), a-d (d)
    assert top_pairs(names, scores, 1) == [("a", "d"), ("a", "b"), ("a", "c")]


def test_box_fraction_is_the_share_of_the_image():
    assert box_fraction(np.array([10, 0, 30, 20]), (40, 20)) == pytest.approx(0.5)
    assert box_fraction(np.array([5, 5, 5, 9]), (40, 20)) == 0.0


def test_overlap_score_option_checks(two_places, tmp_path, capsys):
    out = str(tmp_path / "p.txt")
    assert main(["pairs", "--images", str(two_places), "--out", out, "--overlap-score", "3", "--candidates", "2"]) == 2
    assert "--candidates (2) must be at least --overlap-score (3)" in capsys.readouterr().err
    assert main(["pairs", "--images", str(two_places), "--out", out, "--retrieval", "2", "--candidates", "4"]) == 2
    assert "--candidates is only used by --overlap-score" in capsys.readouterr().err


def test_covisibility_leaves_images_outside_the_model_unpaired(covisible, tmp_path, capsys):
    images, model = covisible
    cv2.imwrite(str(images / "e.png"), np.full((48, 64, 3), 128, np.uint8))
    out = tmp_path / "pairs.txt"
    assert (
        main(["pairs", "--images", str(images), "--out", str(out), "--covisibility", "2", "--model", str(model)]) == 0
    )
    assert all("e.png" not in pair for pair in pairs_of(out))
    assert "1 image(s) of the folder not in the model, left unpaired" in capsys.readouterr().out


def test_overlap_score_cli_runs_the_shipped_network_once_per_candidate(two_places, tmp_path, capsys):
    out = tmp_path / "pairs.txt"
    args = ["pairs", "--images", str(two_places), "--out", str(out), "--long-side", str(SIZE)]
    assert main([*args, "--overlap-score", "1", "--candidates", "2"]) == 0
    printed = capsys.readouterr().out
    calls = int(printed.split("; ")[1].split()[0])
    assert 6 <= calls <= 6 * 2 and "network calls on the 2 most similar images of each" in printed
    assert 3 <= len(pairs_of(out)) <= 6  # each image's best of its two candidates, listed once
