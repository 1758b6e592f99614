"""hloc's file layout (oetr/hloc/io.py): dataset names, dtypes and shapes field by field, the pixel
convention, and the round trip through the readers (both pair orders, hloc's legacy pair names)."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from oetr.hloc.io import (
    ImageFeatures,
    PairIndices,
    list_images,
    list_pairs,
    names_to_pair,
    names_to_pair_old,
    read_colmap_keypoints,
    read_features,
    read_keypoints,
    read_matches,
    write_features,
    write_matches,
)


def _features(rng, n: int, size=(320, 240), dim: int = 128, dtype=np.float32) -> ImageFeatures:
    keypoints = rng.uniform(0, 1, (n, 2)) * size
    if dtype == np.uint8:
        descriptors = rng.integers(0, 256, (n, dim), dtype=np.uint8)
    else:
        descriptors = rng.normal(size=(n, dim)).astype(dtype)
    return ImageFeatures(keypoints, descriptors, rng.uniform(0, 1, n).astype(np.float32), size, 1.5)


@pytest.fixture
def written(tmp_path):
    rng = np.random.default_rng(0)
    features = {"a.png": _features(rng, 5), "sub/c.png": _features(rng, 3, (200, 100)), "empty.png": _features(rng, 0)}
    pairs = [
        PairIndices("a.png", "sub/c.png", np.array([[0, 2], [3, 0]]), np.array([0.9, 0.25])),
        PairIndices("empty.png", "a.png", np.zeros((0, 2), int), np.zeros(0)),
    ]
    write_features(tmp_path / "features.h5", features)
    write_matches(tmp_path / "matches.h5", pairs, {n: len(f.keypoints) for n, f in features.items()})
    return tmp_path, features, pairs


def test_pair_names_are_hlocs():
    assert names_to_pair("sub/a.jpg", "b.jpg") == "sub-a.jpg/b.jpg"
    assert names_to_pair_old("sub/a.jpg", "b.jpg") == "sub-a.jpg_b.jpg"


def test_features_file_has_hlocs_datasets_dtypes_and_shapes(written):
    folder, features, _ = written
    with h5py.File(folder / "features.h5", "r") as f:
        assert set(f) == {"a.png", "sub", "empty.png"} and set(f["sub"]) == {"c.png"}  # "/" nests groups
        for name, feats in features.items():
            group, n = f[name], len(feats.keypoints)
            assert set(group) == {"keypoints", "descriptors", "scores", "image_size"}
            assert group["keypoints"].dtype == np.float32 and group["keypoints"].shape == (n, 2)
            assert group["descriptors"].dtype == np.float32 and group["descriptors"].shape == (128, n)  # (D, N)
            assert group["scores"].dtype == np.float32 and group["scores"].shape == (n,)
            assert group["image_size"].dtype == np.int64 and group["image_size"][()].tolist() == list(feats.size)
            assert group["keypoints"].attrs["uncertainty"] == 1.5
            # hloc's convention: pixel centres at integers, 0.5 less than COLMAP's
            np.testing.assert_allclose(group["keypoints"][()], feats.keypoints - 0.5, atol=1e-4)
            np.testing.assert_array_equal(group["descriptors"][()], feats.descriptors.T)


def test_matches_file_has_hlocs_datasets_dtypes_and_shapes(written):
    folder, _, _ = written
    with h5py.File(folder / "matches.h5", "r") as f:
        assert set(f) == {"a.png", "empty.png"} and set(f["a.png"]) == {"sub-c.png"}  # name0/name1, "/" -> "-"
        group = f["a.png/sub-c.png"]
        assert set(group) == {"matches0", "matching_scores0"}
        assert group["matches0"].dtype == np.int16 and group["matches0"].shape == (5,)  # N0 of image a.png
        assert group["matching_scores0"].dtype == np.float16 and group["matching_scores0"].shape == (5,)
        assert group["matches0"][()].tolist() == [2, -1, -1, 0, -1]
        np.testing.assert_allclose(group["matching_scores0"][()], [0.9, 0, 0, 0.25, 0], atol=1e-3)
        assert f["empty.png/a.png/matches0"].shape == (0,)


def test_indices_beyond_int16_are_written_as_int32(tmp_path):
    pair = PairIndices("a", "b", np.array([[0, 40000]]), np.array([1.0]))
    write_matches(tmp_path / "m.h5", [pair], {"a": 2, "b": 40001})
    with h5py.File(tmp_path / "m.h5", "r") as f:
        assert f["a/b/matches0"].dtype == np.int32
    assert read_matches(tmp_path / "m.h5", "a", "b")[0].tolist() == [[0, 40000]]


def test_round_trip(written):
    folder, features, _ = written
    assert list_images(folder / "features.h5") == ["a.png", "empty.png", "sub/c.png"]
    for name, feats in features.items():
        np.testing.assert_allclose(read_keypoints(folder / "features.h5", name), feats.keypoints - 0.5, atol=1e-4)
        np.testing.assert_allclose(read_colmap_keypoints(folder / "features.h5", name), feats.keypoints, atol=1e-4)
        back = read_features(folder / "features.h5", name)
        np.testing.assert_allclose(back.keypoints, feats.keypoints, atol=1e-4)
        np.testing.assert_array_equal(back.descriptors, feats.descriptors)
        np.testing.assert_array_equal(back.scores, feats.scores)
        assert back.size == feats.size and back.uncertainty == 1.5
    matches, scores = read_matches(folder / "matches.h5", "a.png", "sub/c.png")
    assert matches.dtype == np.int64 and matches.tolist() == [[0, 2], [3, 0]]
    np.testing.assert_allclose(scores, [0.9, 0.25], atol=1e-3)
    reverse, _ = read_matches(folder / "matches.h5", "sub/c.png", "a.png")  # stored the other way round
    assert reverse.tolist() == [[2, 0], [0, 3]]
    assert read_matches(folder / "matches.h5", "a.png", "empty.png")[0].shape == (0, 2)


def test_uint8_descriptors_stay_uint8(tmp_path):
    """Stored as they are, one column per keypoint as hloc has them, and read back the same."""
    feats = _features(np.random.default_rng(1), 4, dim=32, dtype=np.uint8)
    feats.descriptors[0, :2] = (0, 255)  # the ends of the range, which a signed cast or a rescale would move
    write_features(tmp_path / "f.h5", {"a": feats})
    with h5py.File(tmp_path / "f.h5", "r") as f:
        stored = f["a/descriptors"][()]
    assert stored.dtype == np.uint8
    np.testing.assert_array_equal(stored, feats.descriptors.T)
    back = read_features(tmp_path / "f.h5", "a").descriptors
    assert back.dtype == np.uint8
    np.testing.assert_array_equal(back, feats.descriptors)


def test_reader_falls_back_to_legacy_names_and_refuses_bad_files(tmp_path):
    path = tmp_path / "old.h5"
    with h5py.File(path, "w") as f:  # hloc's legacy layout: one flat group "name0_name1"
        f.create_dataset("x-a.jpg_b.jpg/matches0", data=np.array([1, -1, 0], np.int16))
        f.create_dataset("x-a.jpg_b.jpg/matching_scores0", data=np.array([0.5, 0, 0.7], np.float16))
        f.create_dataset("c.jpg/d.jpg/matches0", data=np.array([-2, 0], np.int16))  # a wrapped index
        f.create_dataset("c.jpg/d.jpg/matching_scores0", data=np.zeros(2, np.float16))
    assert read_matches(path, "x/a.jpg", "b.jpg")[0].tolist() == [[0, 1], [2, 0]]
    assert read_matches(path, "b.jpg", "x/a.jpg")[0].tolist() == [[1, 0], [0, 2]]
    with pytest.raises(ValueError, match=r"old\.h5: no matches of the pair a\.jpg b\.jpg"):
        read_matches(path, "a.jpg", "b.jpg")
    with pytest.raises(ValueError, match="negative indices"):
        read_matches(path, "c.jpg", "d.jpg")
    with pytest.raises(ValueError, match=r"no features of image a\.jpg"):
        read_keypoints(path, "a.jpg")


def test_writers_refuse_inconsistent_input(tmp_path):
    bad = ImageFeatures(np.zeros((3, 2)), np.zeros((2, 8), np.float32), np.zeros(3, np.float32), (10, 10))
    with pytest.raises(ValueError, match="image a: 3 keypoints"):
        write_features(tmp_path / "f.h5", {"a": bad})
    assert not (tmp_path / "f.h5").exists() and not list(tmp_path.iterdir())  # no half-written file left
    pair = PairIndices("a", "b", np.array([[0, 5]]), np.array([1.0]))
    with pytest.raises(ValueError, match="outside"):
        write_matches(tmp_path / "m.h5", [pair], {"a": 1, "b": 5})
    twice = [
        PairIndices("a", "b", np.zeros((0, 2), int), np.zeros(0)),
        PairIndices("b", "a", np.zeros((0, 2), int), np.zeros(0)),
    ]
    with pytest.raises(ValueError, match="written twice"):
        write_matches(tmp_path / "m.h5", twice, {"a": 1, "b": 1})


def test_stored_pairs_are_listed_by_their_image_names(written, tmp_path):
    folder, features, _ = written
    names = list_images(folder / "features.h5")
    assert set(names) == set(features)
    # Nested names come back as themselves, not as their pair-group spelling ("sub-c.png").
    assert list_pairs(folder / "matches.h5", names) == [("a.png", "sub/c.png"), ("empty.png", "a.png")]
    with pytest.raises(ValueError, match=r"have the same pair group name sub-c\.png"):
        list_pairs(folder / "matches.h5", [*names, "sub-c.png"])
    with pytest.raises(ValueError, match="names no pair of its features' images"):
        list_pairs(folder / "matches.h5", ["a.png", "empty.png"])
