"""Pose estimators (OpenCV RANSAC / MAGSAC, PoseLib) on normalised points of a scene with a known pose."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from oetr.geometry.cameras import Camera, PairGeometry, Pose
from oetr.geometry.estimators import ESTIMATORS, OpenCVEstimator, make_estimator, normalized_threshold
from oetr.geometry.pinhole import pose_error, project, rotation_error, to_normalized, transform


def _rotation(axis, degrees: float) -> np.ndarray:
    rvec = np.asarray(axis, np.float64) / np.linalg.norm(axis) * np.radians(degrees)
    return cv2.Rodrigues(rvec)[0]


def _known_pose_scene(rng, n: int = 300, noise_px: float = 0.5, outliers: int = 60):
    """Matches of random points seen by two cameras whose relative pose is 15 degrees about a tilted
    axis and a unit-length sideways step; ``outliers`` of them replaced by uniform pixels."""
    T = np.eye(4)
    T[:3, :3] = _rotation([0.3, 1.0, -0.2], 15.0)
    T[:3, 3] = np.array([1.0, 0.2, -0.3]) / np.linalg.norm([1.0, 0.2, -0.3])
    K0 = np.array([[700.0, 0, 320], [0, 700.0, 240], [0, 0, 1]])
    K1 = np.array([[900.0, 0, 330], [0, 905.0, 250], [0, 0, 1]])
    X0 = np.concatenate([rng.uniform(-2, 2, (n, 2)), rng.uniform(5, 10, (n, 1))], axis=1)
    xy0, _ = project(X0, K0)
    xy1, z1 = project(transform(T, X0), K1)
    assert (z1 > 0).all()
    xy0 = xy0 + rng.normal(0, noise_px, xy0.shape)
    xy1 = xy1 + rng.normal(0, noise_px, xy1.shape)
    wrong = rng.choice(n, outliers, replace=False)
    xy1[wrong] = rng.uniform([0, 0], [640, 480], (outliers, 2))
    is_outlier = np.zeros(n, bool)
    is_outlier[wrong] = True
    return to_normalized(xy0, K0), to_normalized(xy1, K1), T, is_outlier, np.mean([700, 700, 900, 905])


@pytest.mark.parametrize("name", list(ESTIMATORS))
def test_every_estimator_recovers_a_known_pose(name):
    x0, x1, T, is_outlier, focal = _known_pose_scene(np.random.default_rng(0))
    R, t, inliers = make_estimator(name)(x0, x1, 1.5 / focal)
    err_R, err_t, _ = pose_error(T, R, t)
    assert err_R < 1.0 and err_t < 3.0, (err_R, err_t)
    assert np.linalg.norm(t) == pytest.approx(1.0) and np.dot(t, T[:3, 3]) > 0  # the true sign
    assert inliers.shape == (len(x0),) and inliers.dtype == bool
    assert inliers[~is_outlier].mean() > 0.9 and inliers[is_outlier].mean() < 0.1


def test_poselib_refinement_beats_opencv_ransac_on_noisy_matches():
    """PoseLib refines on all inliers; over a few seeds its mean rotation error is the smaller one."""
    errors = {"ransac": [], "poselib": []}
    for seed in range(4):
        x0, x1, T, _, focal = _known_pose_scene(np.random.default_rng(seed), noise_px=1.0)
        for name in errors:
            R, t, _ = make_estimator(name)(x0, x1, 1.5 / focal)
            errors[name].append(pose_error(T, R, t)[0])
    assert np.mean(errors["poselib"]) < np.mean(errors["ransac"]), errors


def test_poselib_on_normalised_points_is_poselib_on_pixels():
    """Identity cameras and a normalised threshold give PoseLib's own result for pixels and real cameras
    (equal focal lengths: PoseLib then scales the threshold as the mean focal length does)."""
    import poselib

    x0, x1, *_ = _known_pose_scene(np.random.default_rng(5), noise_px=1.0)
    f, c = 800.0, np.array([320.0, 240.0])
    camera = {"model": "PINHOLE", "width": 640, "height": 480, "params": [f, f, *c]}
    pose, info = poselib.estimate_relative_pose(x0 * f + c, x1 * f + c, camera, camera, {"max_epipolar_error": 1.5})
    R, t, inliers = make_estimator("poselib")(x0, x1, 1.5 / f)
    np.testing.assert_allclose(R, pose.R, atol=1e-9)
    np.testing.assert_allclose(t, pose.t / np.linalg.norm(pose.t), atol=1e-6)
    np.testing.assert_array_equal(inliers, info["inliers"])


@pytest.mark.parametrize("name", list(ESTIMATORS))
def test_too_few_matches_give_no_pose(name):
    x0, x1, *_ = _known_pose_scene(np.random.default_rng(1), n=4, outliers=0)
    assert make_estimator(name)(x0, x1, 1e-3) is None


def test_the_threshold_is_in_normalised_units():
    """A threshold far below the noise finds no consensus worth the name; the noise level does."""
    x0, x1, _, is_outlier, focal = _known_pose_scene(np.random.default_rng(2), noise_px=1.0)
    estimator = make_estimator("poselib")
    tight, loose = estimator(x0, x1, 0.01 / focal), estimator(x0, x1, 3.0 / focal)
    assert loose[2][~is_outlier].mean() > 0.9
    assert tight is None or tight[2].sum() < 0.2 * loose[2].sum()


def test_opencv_keeps_distant_points():
    """Points 180 to 360 baselines away: OpenCV's default cheirality distance (50 baselines) would reject them
    all (no estimate); ours keeps them. They fill the view: points in a few pixels' patch leave the rotation
    undetermined at this parallax, and what RANSAC then returns depends on the OpenCV version's polynomial
    solver (cv2.solvePoly, fixed in 4.14), not on us."""
    rng = np.random.default_rng(3)
    R, t = _rotation([0.2, 1.0, 0.1], 12.0), np.array([0.8, -0.1, 0.2])
    z = rng.uniform(150.0, 300.0, (100, 1))
    X0 = np.concatenate([rng.uniform(-0.4, 0.4, (100, 2)) * z, z], axis=1)  # 0.4 z either way: the whole view
    X1 = X0 @ R.T + t
    estimate = OpenCVEstimator()(X0[:, :2] / X0[:, 2:], X1[:, :2] / X1[:, 2:], 0.5 / 652.5)  # 0.5 px at f = 652.5
    assert estimate is not None
    assert estimate[2].mean() > 0.9  # in front of both cameras, however far
    assert rotation_error(estimate[0], R) < 0.5


@pytest.mark.parametrize("name", ["ransac", "magsac"])
def test_degenerate_matches_give_no_pose_instead_of_an_opencv_error(monkeypatch, name):
    """OpenCV's 5-point solver asserts on some degenerate inputs: that pair fails, the run goes on."""

    def solver_assert(*args, **kwargs):
        raise cv2.error("solvePoly: assertion failed")

    monkeypatch.setattr(cv2, "findEssentialMat", solver_assert)
    x0 = np.random.default_rng(0).uniform(-0.5, 0.5, (30, 2))
    assert make_estimator(name)(x0, x0 + 0.01, 1e-3) is None


def test_unknown_estimator_is_named():
    with pytest.raises(ValueError, match="unknown pose estimator 'lmeds'; choose one of ransac, magsac, poselib"):
        make_estimator("lmeds")


def _old_pixel_threshold(threshold, K0, K1, scale0, scale1) -> float:
    """What the code before normalised thresholds passed to RANSAC: the threshold converted to original
    pixels (times the mean focal length, over the resized mean focal length), then over the mean focal."""
    focal = np.mean([K0[0, 0], K0[1, 1], K1[0, 0], K1[1, 1]])
    resized = np.mean([scale0[0] * K0[0, 0], scale0[1] * K0[1, 1], scale1[0] * K1[0, 0], scale1[1] * K1[1, 1]])
    return float(threshold * focal / resized) / focal


def _geometry(K0, K1) -> PairGeometry:
    return PairGeometry(Camera(K0, 1280, 960), Camera(K1, 1280, 960), Pose.identity())


def test_normalized_threshold_is_the_pixel_threshold_over_the_resized_focal_length():
    K = np.array([[1000.0, 0, 640], [0, 1000.0, 480], [0, 0, 1]])
    assert normalized_threshold(1.0, _geometry(K, K), (0.5, 0.5), (0.5, 0.5)) == pytest.approx(1.0 / 500)
    assert normalized_threshold(1.5, _geometry(K, K), (1, 1), (1, 1)) == pytest.approx(1.5 / 1000)
    # Different cameras and resize ratios: the mean of the resized focal lengths, as before.
    K1 = np.array([[600.0, 0, 300], [0, 640.0, 200], [0, 0, 1]])
    assert normalized_threshold(1.0, _geometry(K, K1), (0.5, 0.5), (1.0, 0.9)) == pytest.approx(
        1.0 / np.mean([500, 500, 600, 576])
    )
    rng = np.random.default_rng(0)
    for _ in range(200):
        K0, K1 = (np.diag([*rng.uniform(200, 3000, 2), 1.0]) for _ in range(2))
        scale0, scale1 = rng.uniform(0.1, 1.5, 2), rng.uniform(0.1, 1.5, 2)
        t = rng.uniform(0.2, 4)
        assert normalized_threshold(t, _geometry(K0, K1), scale0, scale1) == pytest.approx(
            _old_pixel_threshold(t, K0, K1, scale0, scale1), rel=1e-14
        )
