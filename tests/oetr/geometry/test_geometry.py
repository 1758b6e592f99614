"""Epipolar geometry and pose errors against hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from oetr.geometry.pinhole import (
    essential_from_pose,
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


def _scene(rng, n: int):
    """Random points in front of camera 0 (x and y uniform in [-2, 2], z in [4, 8]) that camera 1 (rotated,
    shifted) also sees in front."""
    T = _pose(_rotation([0.2, 1.0, 0.1], 12.0), [0.8, -0.1, 0.2])
    K0 = np.array([[500.0, 0, 320], [0, 510.0, 240], [0, 0, 1]])
    K1 = np.array([[800.0, 0, 300], [0, 800.0, 260], [0, 0, 1]])
    z = rng.uniform(4.0, 8.0, (n, 1))
    X0 = np.concatenate([rng.uniform(-2, 2, (n, 2)), z], axis=1)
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
