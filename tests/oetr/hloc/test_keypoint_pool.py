"""One keypoint set per image from per-pair matches (oetr/hloc/keypoint_pool.py): merging within the
radius, the first keypoint kept, one-to-one matches after merging, only matched keypoints stored."""

from __future__ import annotations

import numpy as np
import pytest

from oetr.hloc.io import PairIndices, read_colmap_keypoints, read_matches, write_features, write_matches
from oetr.hloc.keypoint_pool import FeaturePool, one_to_one
from oetr.matchers import Matches


def _matches(kpts0, kpts1, pairs, scores=None, dim: int = 4) -> Matches:
    """Matches with descriptors that say which keypoint they belong to (row k: all k) and scores 10 + k."""
    kpts0, kpts1 = np.asarray(kpts0, float), np.asarray(kpts1, float)
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    scores = np.ones(len(pairs)) if scores is None else np.asarray(scores, float)

    def desc(n: int, offset: float) -> np.ndarray:
        return np.repeat(offset + np.arange(n, dtype=np.float32)[:, None], dim, 1)

    return Matches(
        kpts0,
        kpts1,
        pairs,
        scores,
        desc(len(kpts0), 0),
        desc(len(kpts1), 100),
        10 + np.arange(len(kpts0), dtype=np.float32),
        10 + np.arange(len(kpts1), dtype=np.float32),
    )


def _pool(*names, radius: float = 1.0) -> FeaturePool:
    pool = FeaturePool(radius)
    for name in names:
        pool.add_image(name, (640, 480))
    return pool


def test_one_point_found_in_two_pairs_is_one_keypoint_that_both_pairs_use(tmp_path):
    """The same physical point of image a found in the crops of two pairs, 0.5 px apart: one keypoint
    of a, and the matches of both pairs point at it (through the files, as hloc reads them)."""
    pool = _pool("a", "b", "c")
    ab = pool.add_pair("a", "b", _matches([[100.2, 50.1], [300, 200]], [[10, 10], [20, 20]], [[0, 0], [1, 1]]))
    ac = pool.add_pair("a", "c", _matches([[400, 400], [100.6, 50.4]], [[30, 30], [40, 40]], [[1, 0], [0, 1]]))
    features = pool.features()
    assert len(features["a"].keypoints) == 3  # (100.2, 50.1), (300, 200), (400, 400)
    write_features(tmp_path / "features.h5", features)
    pairs = [PairIndices("a", "b", ab.matches, ab.scores), PairIndices("a", "c", ac.matches, ac.scores)]
    write_matches(tmp_path / "matches.h5", pairs, {n: len(f.keypoints) for n, f in features.items()})
    keypoints = read_colmap_keypoints(tmp_path / "features.h5", "a")
    m_ab, _ = read_matches(tmp_path / "matches.h5", "a", "b")
    m_ac, _ = read_matches(tmp_path / "matches.h5", "a", "c")
    shared = {int(i) for i, j in m_ab if j == 0} & {int(i) for i, j in m_ac if j == 0}
    assert len(shared) == 1
    np.testing.assert_allclose(keypoints[shared.pop()], [100.2, 50.1], atol=1e-4)  # the first one found


def test_keypoints_further_than_the_radius_stay_apart():
    pool = _pool("a", "b", "c")
    pool.add_pair("a", "b", _matches([[100, 50]], [[10, 10]], [[0, 0]]))
    pool.add_pair("a", "c", _matches([[101.1, 50]], [[10, 10]], [[0, 0]]))  # 1.1 px away
    pool.add_pair("b", "c", _matches([[10.7, 10.7]], [[10.5, 10.5]], [[0, 0]]))  # b: 0.99 px away, c: 0.71 px
    features = pool.features()
    assert len(features["a"].keypoints) == 2 and len(features["b"].keypoints) == 1
    assert len(features["c"].keypoints) == 1


def test_radius_zero_merges_only_the_same_position():
    pool = _pool("a", "b", radius=0.0)
    pool.add_pair("a", "b", _matches([[5, 5], [5, 5], [5.01, 5]], [[1, 1], [2, 2], [3, 3]], [[0, 0], [1, 1], [2, 2]]))
    assert len(pool.features()["a"].keypoints) == 2


def test_two_keypoints_of_one_crop_on_one_pooled_keypoint_give_one_match():
    """Image a's crop has two keypoints 0.3 px apart matched to two different keypoints of b: one
    match is kept (the higher score), the other would map a second match onto the same keypoint of a;
    the keypoint of b that only it used is not pooled."""
    pool = _pool("a", "b")
    m = _matches([[50, 50], [50.3, 50]], [[10, 10], [200, 100]], [[0, 0], [1, 1]], scores=[0.2, 0.9])
    pooled = pool.add_pair("a", "b", m)
    assert pooled.matches.tolist() == [[0, 0]] and pooled.scores.tolist() == [0.9]
    assert (pooled.duplicates, pooled.conflicts) == (0, 1)
    features = pool.features()
    np.testing.assert_array_equal(features["a"].keypoints, [[50, 50]])  # the first keypoint's position...
    np.testing.assert_array_equal(features["b"].keypoints, [[200, 100]])  # ...and only b's matched keypoint
    np.testing.assert_array_equal(features["b"].descriptors[0], [101] * 4)


def test_duplicate_matches_after_merging_are_one():
    """SIFT's keypoints of two orientations at one spot, in both images, matched pairwise: one match."""
    pool = _pool("a", "b")
    m = _matches([[50, 50], [50, 50]], [[80, 20], [80.2, 20]], [[0, 0], [1, 1]], scores=[0.5, 0.5])
    pooled = pool.add_pair("a", "b", m)
    assert pooled.matches.tolist() == [[0, 0]] and (pooled.duplicates, pooled.conflicts) == (1, 0)
    assert [len(f.keypoints) for f in pool.features().values()] == [1, 1]


def test_the_first_keypoint_is_kept_and_later_ones_only_add_matches():
    pool = _pool("a", "b", "c")
    pool.add_pair("a", "b", _matches([[7, 7], [60, 60]], [[1, 1], [2, 2]], [[1, 0]]))
    first = pool.features()["a"]
    pool.add_pair("a", "c", _matches([[60.5, 60], [90, 90]], [[3, 3], [4, 4]], [[0, 0], [1, 1]]))
    a = pool.features()["a"]
    np.testing.assert_array_equal(a.keypoints, [[60, 60], [90, 90]])
    np.testing.assert_array_equal(a.descriptors[0], first.descriptors[0])
    assert a.scores.tolist() == [11, 11] and a.descriptors[1].tolist() == [1] * 4  # (90, 90) was row 1


def test_only_matched_keypoints_are_stored_and_every_one_is_matched():
    rng = np.random.default_rng(3)
    pool = _pool("a", "b", "c", "lonely")
    kept = {}
    for other in ("b", "c"):
        k0, k1 = rng.uniform(0, 400, (500, 2)), rng.uniform(0, 400, (500, 2))
        pairs = np.stack([rng.choice(500, 40, replace=False), rng.choice(500, 40, replace=False)], 1)
        kept[other] = pool.add_pair("a", other, _matches(k0, k1, pairs, rng.uniform(size=40))).matches
    features = pool.features()
    used = set(kept["b"][:, 0]) | set(kept["c"][:, 0])
    assert len(features["a"].keypoints) == len(used) == len(kept["b"]) + len(kept["c"])  # 80, no merges here
    assert len(features["b"].keypoints) == 40 and set(kept["b"][:, 1]) == set(range(40))
    lonely = features["lonely"]  # named by the pairs file, matched nothing: written empty
    assert lonely.keypoints.shape == (0, 2) and lonely.descriptors.shape == (0, 4) and lonely.scores.shape == (0,)


def test_pooling_is_deterministic():
    def run() -> list[np.ndarray]:
        rng = np.random.default_rng(5)
        pool, out = _pool("a", "b", "c"), []
        for other in ("b", "c"):
            k = rng.uniform(0, 50, (300, 2))  # dense: many merges and conflicts
            pairs = np.stack([np.arange(300), rng.permutation(300)], 1)
            out.append(pool.add_pair("a", other, _matches(k, k * 1.01, pairs, rng.uniform(size=300))).matches)
        return [*out, *(f.keypoints for f in pool.features().values())]

    first, second = run(), run()
    assert all(np.array_equal(x, y) for x, y in zip(first, second, strict=True))


def test_one_to_one_keeps_the_best_and_the_first_on_ties():
    index0, index1 = np.array([0, 0, 1, 2]), np.array([0, 1, 1, 2])
    assert one_to_one(index0, index1, np.array([0.5, 0.5, 0.9, 0.1])).tolist() == [True, False, True, True]
    assert one_to_one(index0[:2], index1[:2], np.array([0.5, 0.5])).tolist() == [True, False]


def test_bad_pairs_are_refused():
    pool = _pool("a", "b")
    with pytest.raises(ValueError, match="with itself"):
        pool.add_pair("a", "a", _matches([[1, 1]], [[1, 1]], [[0, 0]]))
    no_descriptors = Matches(np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((1, 2), np.int64), np.ones(1))
    with pytest.raises(ValueError, match="no descriptors"):
        pool.add_pair("a", "b", no_descriptors)
    with pytest.raises(ValueError, match="merge radius"):
        FeaturePool(-1)
