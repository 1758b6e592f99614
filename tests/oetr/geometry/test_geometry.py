"""Epipolar geometry, pose errors and relative pose estimation against hand-computed cases."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from oetr.geometry.pinhole import (
    essential_from_pose,
    estimate_relative_pose,
    pose_error,
    project,
    rotation_error,
    skew,
    symmetric_epipolar_distance,
    to_normalized,
    transform,
    translation_error,
)


def _rotation(axis, degrees: float) -> np.ndarray:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    a = np.radians(degrees)
    return np.eye(3) + np.sin(a) * skew(axis) + (1 - np.cos(a)) * skew(axis) @ skew(axis)


def _pose(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _scene(rng, n: int, depth=(4.0, 8.0), spread: float | None = None):
    """Random points in front of camera 0 that camera 1 (rotated, shifted) also sees in front: x and y
    uniform in [-2, 2], or with ``spread`` in [-spread z, spread z] (the same share of the view at any depth)."""
    T = _pose(_rotation([0.2, 1.0, 0.1], 12.0), [0.8, -0.1, 0.2])
    K0 = np.array([[500.0, 0, 320], [0, 510.0, 240], [0, 0, 1]])
    K1 = np.array([[800.0, 0, 300], [0, 800.0, 260], [0, 0, 1]])
    z = rng.uniform(*depth, (n, 1))
    lateral = rng.uniform(-2, 2, (n, 2)) if spread is None else rng.uniform(-spread, spread, (n, 2)) * z
    X0 = np.concatenate([lateral, z], axis=1)
    xy0, _ = project(X0, K0)
    xy1, z1 = project(transform(T, X0), K1)
    assert (z1 > 0).all()
    return xy0, xy1, K0, K1, T


def test_to_normalized_inverts_K():
    K = np.array([[500.0, 2.0, 320.0], [0, 480.0, 240.0], [0, 0, 1]])
    xy = np.array([[0.0, 0.0], [320.0, 240.0], [640.5, 10.25]])
    n = to_normalized(xy, K)
    back = np.concatenate([n, np.ones((3, 1))], 1) @ K.T
    np.testing.assert_allclose(back[:, :2], xy, atol=1e-12)
    np.testing.assert_allclose(n[1], [0.0, 0.0])


def test_essential_from_pose_satisfies_the_epipolar_constraint():
    xy0, xy1, K0, K1, T = _scene(np.random.default_rng(0), 50)
    x0, x1 = to_normalized(xy0, K0), to_normalized(xy1, K1)
    E = essential_from_pose(T)
    residual = np.sum(np.c_[x1, np.ones(50)] * (np.c_[x0, np.ones(50)] @ E.T), axis=1)
    assert np.abs(residual).max() < 1e-12
    assert symmetric_epipolar_distance(x0, x1, E).max() < 1e-20


def test_symmetric_epipolar_distance_hand_computed():
    # Pure sideways translation: epipolar lines are the rows y = const in both images. A point moved
    # off its line by delta lies delta from the line in image 1, and so does its partner in image 0.
    E = essential_from_pose(_pose(np.eye(3), [1.0, 0.0, 0.0]))
    x0 = np.array([[0.1, 0.2], [-0.3, 0.05]])
    x1 = np.array([[0.4, 0.2 + 0.01], [0.0, 0.05 - 0.03]])
    expected = 2 * np.array([0.01, 0.03]) ** 2  # delta^2 in each image
    np.testing.assert_allclose(symmetric_epipolar_distance(x0, x1, E), expected, rtol=1e-9)
    # A distance does not depend on the scale of E (what the squared denominators ensure).
    np.testing.assert_allclose(symmetric_epipolar_distance(x0, x1, 7.5 * E), expected, rtol=1e-9)


def test_symmetric_epipolar_distance_equals_point_to_line_distances():
    rng = np.random.default_rng(1)
    E = essential_from_pose(_pose(_rotation([1, 2, 3], 20), [0.3, -0.5, 1.0]))
    x0, x1 = rng.normal(0, 0.3, (20, 2)), rng.normal(0, 0.3, (20, 2))
    h0, h1 = np.c_[x0, np.ones(20)], np.c_[x1, np.ones(20)]
    lines1, lines0 = h0 @ E.T, h1 @ E  # (a, b, c): a x + b y + c = 0
    d1 = np.sum(h1 * lines1, 1) / np.hypot(lines1[:, 0], lines1[:, 1])
    d0 = np.sum(h0 * lines0, 1) / np.hypot(lines0[:, 0], lines0[:, 1])
    np.testing.assert_allclose(symmetric_epipolar_distance(x0, x1, E), d0**2 + d1**2, rtol=1e-9)


def test_rotation_error_is_the_relative_angle():
    assert rotation_error(np.eye(3), np.eye(3)) == pytest.approx(0.0, abs=1e-6)
    R = _rotation([0, 0, 1], 30.0)
    assert rotation_error(R, np.eye(3)) == pytest.approx(30.0)
    assert rotation_error(R @ _rotation([1, 0, 0], 5.0), R) == pytest.approx(5.0)
    assert rotation_error(_rotation([0, 1, 0], 180.0), np.eye(3)) == pytest.approx(180.0)


def test_translation_error_folds_the_sign_ambiguity():
    t = np.array([1.0, 0.0, 0.0])
    assert translation_error(t, t) == pytest.approx(0.0)
    assert translation_error(-t, t) == pytest.approx(0.0)  # 180 degrees folds to 0
    assert translation_error(3 * t, t) == pytest.approx(0.0)  # scale-free
    assert translation_error(np.array([0.0, 2.0, 0.0]), t) == pytest.approx(90.0)
    c, s = np.cos(np.radians(120)), np.sin(np.radians(120))
    assert translation_error(np.array([c, s, 0.0]), t) == pytest.approx(60.0)  # min(120, 60)
    assert translation_error(np.array([1.0, 1.0, 0.0]), t) == pytest.approx(45.0)
    assert translation_error(t, np.zeros(3)) == 0.0  # pure rotation: no direction to get wrong


def test_pose_error_is_the_max_and_failure_is_inf():
    T = _pose(np.eye(3), [0.0, 0.0, 2.0])
    err_R, err_t, err = pose_error(T, _rotation([0, 1, 0], 4.0), np.array([0.0, np.sin(0.1), -np.cos(0.1)]))
    assert err_R == pytest.approx(4.0)
    assert err_t == pytest.approx(np.degrees(0.1))  # -t direction, 5.73 degrees off
    assert err == pytest.approx(max(4.0, np.degrees(0.1)))
    assert pose_error(T, None, None) == (np.inf, np.inf, np.inf)


@pytest.mark.parametrize("method", [cv2.RANSAC, cv2.USAC_MAGSAC], ids=["ransac", "magsac"])
def test_estimate_relative_pose_with_noise_and_outliers(method):
    rng = np.random.default_rng(2)
    xy0, xy1, K0, K1, T = _scene(rng, 300)
    xy1 = xy1 + rng.normal(0, 0.3, xy1.shape)
    outliers = rng.choice(300, 60, replace=False)
    xy1[outliers] = rng.uniform([0, 0], [640, 480], (60, 2))
    R, t, inliers = estimate_relative_pose(xy0, xy1, K0, K1, threshold=1.0, method=method)
    assert pose_error(T, R, t)[2] < 2.0
    assert np.linalg.norm(t) == pytest.approx(1.0)
    assert np.dot(t, T[:3, 3]) > 0  # cheirality picks the true sign
    is_outlier = np.zeros(300, bool)
    is_outlier[outliers] = True
    assert inliers[~is_outlier].mean() > 0.9 and inliers[is_outlier].mean() < 0.1


def test_estimate_relative_pose_keeps_distant_points():
    # Points 180 to 360 baselines away: OpenCV's default cheirality distance (50 baselines) would
    # reject them all (no estimate); ours keeps them. They fill the view (spread): points in a few
    # pixels' patch leave the rotation undetermined at this parallax, and what RANSAC then returns
    # depends on the OpenCV version's polynomial solver (cv2.solvePoly, fixed in 4.14), not on us.
    rng = np.random.default_rng(3)
    xy0, xy1, K0, K1, T = _scene(rng, 100, depth=(150.0, 300.0), spread=0.4)
    estimate = estimate_relative_pose(xy0, xy1, K0, K1, threshold=0.5)
    assert estimate is not None
    assert estimate[2].mean() > 0.9  # in front of both cameras, however far
    assert rotation_error(estimate[0], T[:3, :3]) < 0.5


def test_estimate_relative_pose_needs_five_matches():
    xy0, xy1, K0, K1, _ = _scene(np.random.default_rng(4), 4)
    assert estimate_relative_pose(xy0, xy1, K0, K1) is None


def test_degenerate_matches_give_no_pose_instead_of_an_opencv_error(monkeypatch):
    """OpenCV's 5-point solver asserts on some degenerate inputs: that pair fails, the run goes on."""

    def solver_assert(*args, **kwargs):
        raise cv2.error("solvePoly: assertion failed")

    monkeypatch.setattr(cv2, "findEssentialMat", solver_assert)
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    points = np.random.default_rng(0).uniform(0, 400, (30, 2))
    assert estimate_relative_pose(points, points + 5, K, K) is None
