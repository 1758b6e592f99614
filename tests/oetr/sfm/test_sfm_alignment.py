"""Similarity alignment and pose accuracy (oetr.sfm.alignment, oetr.sfm.accuracy) against analytic cases:
a known similarity is recovered exactly with zero errors, and known perturbations give hand-computed errors."""

from __future__ import annotations

import cv2  # noqa: F401  (before pycolmap)
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from datagen.synth.cameras import intrinsics, look_at
from oetr.geometry.cameras import Camera, Pose
from oetr.sfm import align_centers, pose_accuracy
from oetr.sfm.alignment import Similarity

CAMERA = Camera(intrinsics(320, 240, 60.0), 320, 240)


def _ground_truth(centers) -> dict[str, tuple[Camera, Pose]]:
    """Cameras at ``centers`` looking at a point below them (never along their own line)."""
    return {f"im{i}": (CAMERA, look_at(np.array(c, float), np.array([0.1, 0.2, -5.0]))) for i, c in enumerate(centers)}


def _in_model_frame(ground_truth, sim: Similarity) -> dict[str, Pose]:
    """The ground-truth poses expressed in a model frame related to it by ``x_gt = sim(x_model)``."""
    poses = {}
    for name, (_, pose) in ground_truth.items():
        # x_cam = R_c x_gt + t_c, x_gt = s R x_model + t; camera units shrink by 1/s with the model's.
        matrix = np.eye(4)
        matrix[:3, :3] = pose.R @ sim.R
        matrix[:3, 3] = (pose.R @ sim.t + pose.t) / sim.scale
        poses[name] = Pose(matrix)
    return poses


SIM = Similarity(2.5, Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix(), np.array([1.0, -2.0, 3.0]))
CENTERS = [[0, 0, 0], [2, 0, 0], [0, 3, 0], [1, 1, 1], [-1, 2, 0.5]]


PLANE_THROUGH_ORIGIN = [[0, 0, 0], [2, 0, 0], [0, 3, 0], [1, 1, 0], [-1, 2, 0]]  # pycolmap.estimate_sim3d: None


@pytest.mark.parametrize("centers", [CENTERS, PLANE_THROUGH_ORIGIN], ids=["general", "plane through the origin"])
def test_a_known_similarity_is_recovered_exactly(centers):
    src = np.array(centers, float)
    found = align_centers(src, SIM.apply(src))
    assert found.scale == pytest.approx(2.5, abs=1e-12)
    np.testing.assert_allclose(found.R, SIM.R, atol=1e-12)
    np.testing.assert_allclose(found.t, SIM.t, atol=1e-12)


def test_a_mirror_image_is_fitted_by_a_rotation_not_a_reflection():
    src = np.array(CENTERS, float)
    found = align_centers(src, src * [1.0, 1.0, -1.0])
    assert np.linalg.det(found.R) == pytest.approx(1.0)
    np.testing.assert_allclose(found.R @ found.R.T, np.eye(3), atol=1e-12)


def test_align_pose_moves_the_centre_with_the_similarity():
    pose = _ground_truth(CENTERS)["im3"][1]
    aligned = SIM.align_pose(pose)
    np.testing.assert_allclose(aligned.center, SIM.apply(pose.center), atol=1e-12)
    np.testing.assert_allclose(aligned.R, pose.R @ SIM.R.T, atol=1e-12)
    # A world point seen by the camera keeps its camera coordinates, scaled to target units.
    x = np.array([0.3, -0.4, -2.0])
    np.testing.assert_allclose(aligned.transform(SIM.apply(x)), SIM.scale * pose.transform(x), atol=1e-12)


def test_exact_poses_in_another_frame_have_zero_errors():
    ground_truth = _ground_truth(CENTERS)
    model = _in_model_frame(ground_truth, Similarity(0.4, SIM.R, SIM.t))
    accuracy = pose_accuracy(model, ground_truth)
    assert accuracy.alignment.scale == pytest.approx(0.4, abs=1e-12)
    assert max(accuracy.rotation_errors.values()) < 1e-5  # degrees (arccos near 1)
    assert max(accuracy.position_errors.values()) < 1e-12
    assert set(accuracy.rotation_shares.values()) == set(accuracy.position_shares.values()) == {1.0}


def test_a_rotated_camera_has_that_rotation_error_only():
    ground_truth = _ground_truth(CENTERS)
    model = _in_model_frame(ground_truth, SIM)
    turn = np.eye(4)
    turn[:3, :3] = Rotation.from_rotvec(np.radians(3.0) * np.array([0.0, 0.6, 0.8])).as_matrix()
    model["im2"] = Pose(turn) @ Pose(model["im2"].matrix)  # turned about its own centre: the centre stays
    accuracy = pose_accuracy(model, ground_truth)
    assert accuracy.rotation_errors["im2"] == pytest.approx(3.0, abs=1e-9)
    assert max(e for n, e in accuracy.rotation_errors.items() if n != "im2") < 1e-5
    assert max(accuracy.position_errors.values()) < 1e-12
    assert accuracy.rotation_shares == {1.0: 0.8, 5.0: 1.0, 10.0: 1.0}


def test_shifted_centres_give_the_hand_computed_error():
    """Ground-truth centres on the unit square's corners (+-1, 0, 0), (0, +-1, 0); estimated ones lifted by
    +d (x axis) and -d (y axis). Centroids and cross-covariance ``diag(2, 2, 0)`` stay those of the truth:
    R = I, t = 0, s = trace / spread = 4 / (4 (1 + d^2)). Each aligned centre, ``s (1, 0, d)`` for one, is
    ``sqrt((1 - s)^2 + (s d)^2) = d / sqrt(1 + d^2)`` from its truth; the scene extent is 1."""
    d = 0.03
    gt_centers = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]], float)
    ground_truth = _ground_truth(gt_centers)
    model = {}
    for (name, (_, pose)), lift in zip(ground_truth.items(), [d, d, -d, -d], strict=True):
        shifted = pose.matrix.copy()
        shifted[:3, 3] = -pose.R @ (pose.center + np.array([0.0, 0.0, lift]))  # same rotation, centre lifted
        model[name] = Pose(shifted)
    accuracy = pose_accuracy(model, ground_truth, position_thresholds=(0.01, 0.05))
    assert accuracy.scene_extent == pytest.approx(1.0)
    assert accuracy.alignment.scale == pytest.approx(1 / (1 + d**2), abs=1e-12)
    np.testing.assert_allclose(accuracy.alignment.R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(list(accuracy.position_errors.values()), d / np.sqrt(1 + d**2), atol=1e-12)
    assert accuracy.position_shares == {0.01: 0.0, 0.05: 1.0}
    assert max(accuracy.rotation_errors.values()) < 1e-5


def test_unregistered_images_count_as_failures():
    ground_truth = _ground_truth(CENTERS)
    model = _in_model_frame(ground_truth, SIM)
    del model["im4"]
    model["not-in-gt"] = model["im0"]  # registered images without ground truth are ignored
    accuracy = pose_accuracy(model, ground_truth)
    assert (accuracy.num_gt, accuracy.num_registered) == (5, 4)
    assert set(accuracy.rotation_errors) == {"im0", "im1", "im2", "im3"}
    assert set(accuracy.rotation_shares.values()) == set(accuracy.position_shares.values()) == {0.8}


@pytest.mark.parametrize(
    "centers",
    [CENTERS[:2], [[0, 0, 0], [1, 1, 1], [2, 2, 2], [3, 3, 3]]],
    ids=["two centres", "collinear centres"],
)
def test_undetermined_alignment_fails_every_image(centers):
    ground_truth = _ground_truth(centers)
    accuracy = pose_accuracy(_in_model_frame(ground_truth, SIM), ground_truth)
    assert accuracy.alignment is None and accuracy.num_registered == len(centers)
    assert accuracy.rotation_errors == {} and accuracy.median_rotation_error is None
    assert set(accuracy.rotation_shares.values()) == set(accuracy.position_shares.values()) == {0.0}
