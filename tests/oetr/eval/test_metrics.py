"""Pose AUC, mAA, precision, matching score and their aggregation against hand-computed values."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from oetr.eval.metrics import (
    RANSAC_THRESHOLD,
    PairResult,
    aggregate,
    evaluate_pair,
    mean_average_accuracy,
    pose_auc,
    summarize,
)
from oetr.geometry.cameras import Camera, PairGeometry, Pose
from oetr.geometry.estimators import OpenCVEstimator


def test_pose_auc_hand_computed():
    # Recall curve through (0, 0), (1, 1/4), (3, 2/4); the two failures never reach it.
    errors = [3.0, np.inf, 1.0, np.inf]
    # @2: 0.5*1*0.25 + 1*0.25 = 0.375 -> /2. @5: 0.125 + (0.25+0.5)/2*2 + 0.5*2 = 1.875 -> /5.
    # @10: 0.125 + 0.75 + 0.5*7 = 4.375 -> /10.
    assert pose_auc(errors, [2, 5, 10]) == pytest.approx([0.1875, 0.375, 0.4375])


def test_pose_auc_limits():
    assert pose_auc([0.0, 0.0], [5, 10, 20]) == pytest.approx([1.0, 1.0, 1.0])
    assert pose_auc([np.inf] * 3) == [0.0, 0.0, 0.0]
    assert pose_auc([]) == [0.0, 0.0, 0.0]
    assert pose_auc([5.0], [5]) == [0.0]  # an error at the threshold adds nothing yet
    assert pose_auc([2.5], [5]) == pytest.approx([(0.5 * 2.5 * 1 + 2.5 * 1) / 5])


def test_mean_average_accuracy_hand_computed():
    errors = [0.5, 2.5, 9.99, 15.0, np.inf]
    # Share below t for t = 1..10: 1/5, 1/5, then 2/5 for t = 3..9, then 3/5 at t = 10.
    assert mean_average_accuracy(errors) == pytest.approx((0.2 * 2 + 0.4 * 7 + 0.6) / 10)
    assert mean_average_accuracy([3.0]) == pytest.approx(0.7)  # strictly below: counts from t = 4
    assert mean_average_accuracy([np.inf, np.inf]) == 0.0
    assert mean_average_accuracy([]) == 0.0


def _pair(rng, n: int):
    camera0 = Camera(np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]]), 640, 480)
    camera1 = Camera(np.array([[700.0, 0, 330], [0, 700.0, 250], [0, 0, 1]]), 640, 480)
    c, s = np.cos(0.15), np.sin(0.15)
    T = Pose.from_rt([[c, 0, s], [0, 1, 0], [-s, 0, c]], [-1.0, 0.05, 0.1])
    X = np.c_[rng.uniform(-2, 2, (n, 2)), rng.uniform(5, 9, n)]
    return camera0.project(X)[0], camera1.project(T.transform(X))[0], PairGeometry(camera0, camera1, T)


def test_evaluate_pair_precision_matching_score_and_pose():
    rng = np.random.default_rng(0)
    xy0, xy1, geometry = _pair(rng, 60)
    xy1[:20] += [0.0, 40.0]  # 40 px off: far beyond sqrt(5e-4) * 700 = 16 px of epipolar distance
    r = evaluate_pair(xy0, xy1, geometry, num_keypoints0=200, num_keypoints1=150, key="a", scale_ratio=2.5)
    assert (r.num_matches, r.num_correct) == (60, 40)
    assert r.precision == pytest.approx(40 / 60)
    assert r.matching_score == pytest.approx(40 / 200)
    assert r.error_pose < 0.1 and r.num_inliers >= 40
    assert r.error_pose == max(r.error_R, r.error_t)


def test_evaluate_pair_failure_is_inf():
    rng = np.random.default_rng(1)
    xy0, xy1, geometry = _pair(rng, 4)
    r = evaluate_pair(xy0, xy1, geometry, num_keypoints0=10, num_keypoints1=10)
    assert math.isinf(r.error_pose) and math.isinf(r.error_R) and r.num_inliers == 0
    assert r.precision == 1.0 and r.matching_score == pytest.approx(0.4)
    empty = evaluate_pair(np.zeros((0, 2)), np.zeros((0, 2)), geometry, num_keypoints0=0, num_keypoints1=0)
    assert math.isinf(empty.error_pose) and empty.precision == 0.0 and empty.matching_score == 0.0
    # Failures survive a JSON round trip.
    assert math.isinf(json.loads(json.dumps(r.to_dict()))["error_pose"])


def test_evaluate_pair_thresholds_by_the_mean_focal_length():
    """The default inlier threshold: 1 px over mean(600, 600, 700, 700) = 650 px, the estimate OpenCV's
    RANSAC on the K-normalised matches at that threshold, to the last bit."""
    seen = []

    def estimator(x0, x1, threshold):
        seen.append(threshold)
        return OpenCVEstimator()(x0, x1, threshold)

    xy0, xy1, geometry = _pair(np.random.default_rng(2), 60)
    xy1 += np.random.default_rng(3).normal(0, 0.5, xy1.shape)
    ours = evaluate_pair(xy0, xy1, geometry, 60, 60, estimator=estimator)
    assert seen == [RANSAC_THRESHOLD / 650]
    direct = evaluate_pair(xy0, xy1, geometry, 60, 60, threshold=1 / 650)
    assert ours == direct and math.isfinite(ours.error_pose)


def _result(error: float, scale_ratio=None, precision=0.5, path="plain") -> PairResult:
    return PairResult("k", error, error, error, 100, 100, 10, 5, 5, precision, 0.05, scale_ratio, path)


def test_summarize_and_strata():
    results = [
        _result(1.0, 1.5),
        _result(3.0, 2.5, precision=1.0),
        _result(np.inf, 3.5, precision=0.0, path="guided"),
        _result(np.inf, 7.0, path="guided"),
        _result(2.0, None),
    ]
    summary = aggregate(results)
    assert summary["pairs"] == 5 and summary["failures"] == 2
    assert summary["auc@5"] == pytest.approx(pose_auc([1, 3, np.inf, np.inf, 2], [5])[0])
    assert summary["maa@10"] == pytest.approx(mean_average_accuracy([1, 3, np.inf, np.inf, 2]))
    assert summary["precision"] == pytest.approx(0.5)
    assert summary["paths"] == {"plain": 3, "guided": 2}
    strata = summary["strata"]
    assert list(strata) == ["[1,2)", "[2,3)", "[3,4)", "[4,inf)"]
    assert [s["pairs"] for s in strata.values()] == [1, 1, 1, 1]
    assert strata["[2,3)"]["precision"] == 1.0 and strata["[4,inf)"]["failures"] == 1
    assert summarize([])["pairs"] == 0 and summarize([])["auc@10"] == 0.0


# --- Real data (../shared/data; skipped when absent) ---------------------------------------------


def _read_scannet_pairs(path):
    """SuperGlue's pairs file: ``name0 name1 rot0 rot1 K0(9) K1(9) T_0to1(16)`` per line."""
    for line in path.read_text().splitlines():
        f = line.split()
        yield (
            f[0],
            f[1],
            np.array(f[4:13], float).reshape(3, 3),
            np.array(f[13:22], float).reshape(3, 3),
            np.array(f[22:38], float).reshape(4, 4),
        )


def _sift_results(pairs, long_side: int):
    from datagen.io import read_image
    from oetr.guidance.matching import match_pair
    from oetr.matchers import make_matcher

    sift = make_matcher("sift", max_keypoints=2048)
    for path0, path1, K0, K1, T in pairs:
        image0, image1 = read_image(path0), read_image(path1)
        cameras = (Camera(K, image.shape[1], image.shape[0]) for K, image in ((K0, image0), (K1, image1)))
        m = match_pair(sift, image0, image1, long_side=long_side).matches
        geometry = PairGeometry(*cameras, Pose(T))
        yield evaluate_pair(m.mkpts0, m.mkpts1, geometry, len(m.kpts0), len(m.kpts1), key=path0.name)


@pytest.mark.slow
@pytest.mark.shared_data
def test_scannet_sample_pose_with_sift(shared_data):
    root = shared_data / "scannet_sample"
    pairs = [
        (root / "images" / a, root / "images" / b, K0, K1, T)
        for a, b, K0, K1, T in _read_scannet_pairs(root / "pairs_with_gt.txt")
    ]
    summary = aggregate(list(_sift_results(pairs, long_side=640)))
    # Indoor, blurry, wide-baseline pairs chosen to show off SuperGlue: SIFT finds ~20 matches a
    # pair. Observed: AUC@5/10/20 0.039/0.053/0.060, precision 0.146, matching score 0.010.
    assert summary["pairs"] == 15 and summary["failures"] == 0
    assert summary["precision"] > 0.1  # under the inverse pose (a convention slip) it is 0.03
