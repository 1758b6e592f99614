"""The geometry vocabulary (oetr.geometry.cameras) against hand-computed values: resizing, cropping, mirroring and
turning an image move its pixels and its camera together; poses compose, invert and swap."""

from __future__ import annotations

import numpy as np
import pytest

from oetr.geometry.cameras import Camera, PairGeometry, Pose

K = np.array([[400.0, 0.0, 170.0], [0.0, 410.0, 95.0], [0.0, 0.0, 1.0]])
CAMERA = Camera(K, 320, 200)
POINT = np.array([0.3, -0.2, 3.0])  # a camera-frame point in front of the camera


def _pose(angle: float, axis: int, t) -> Pose:
    c, s = np.cos(angle), np.sin(angle)
    i, j = [a for a in range(3) if a != axis]
    T = np.eye(4)
    T[i, i], T[i, j], T[j, i], T[j, j] = c, -s, s, c
    T[:3, 3] = t
    return Pose(T)


def test_project_and_unproject_are_inverse_and_use_pixel_corners():
    xy, z = CAMERA.project(POINT)
    assert z == 3.0
    np.testing.assert_allclose(xy, [400 * 0.1 + 170, 410 * -0.2 / 3 + 95])
    np.testing.assert_allclose(CAMERA.unproject(xy, z), POINT)
    # Corner convention: the image covers [0, W) x [0, H).
    assert CAMERA.contains(np.array([[0.0, 0.0], [319.99, 199.99]])).all()
    assert not CAMERA.contains(np.array([[320.0, 10.0], [10.0, -0.01]])).any()


def test_resized_and_scaled_move_pixels_with_the_image():
    half = CAMERA.resized(160, 100)
    assert half.size == (160, 100)
    np.testing.assert_allclose(half.project(POINT)[0], CAMERA.project(POINT)[0] / 2)
    odd = CAMERA.scaled(0.25, 0.5)  # unequal factors, size rounded
    assert odd.size == (80, 100)
    np.testing.assert_allclose(odd.project(POINT)[0], CAMERA.project(POINT)[0] * [0.25, 0.5])


def test_cropped_shifts_the_principal_point():
    crop = CAMERA.cropped(30, 20, 230, 170)
    assert crop.size == (200, 150)
    np.testing.assert_allclose(crop.project(POINT)[0], CAMERA.project(POINT)[0] - [30, 20])


def test_mirrored_camera_and_pose_describe_the_mirrored_images():
    """A point seen at x in image 0 is seen at W - x in the mirrored image, with a positive focal length,
    and the mirrored pose still maps the mirrored camera-0 point to the mirrored camera-1 point."""
    mirrored = CAMERA.mirrored()
    S = np.diag([-1.0, 1.0, 1.0])
    xy = CAMERA.project(POINT)[0]
    np.testing.assert_allclose(mirrored.project(S @ POINT)[0], [320 - xy[0], xy[1]])
    assert mirrored.K[0, 0] > 0
    T = _pose(0.3, 1, [0.5, -0.1, 0.2])
    np.testing.assert_allclose(T.mirrored().transform(S @ POINT), S @ T.transform(POINT))
    np.testing.assert_allclose(np.linalg.det(T.mirrored().R), 1.0)


@pytest.mark.parametrize("turns", [0, 1, 2, 3])
def test_rot90_turns_pixels_and_camera_together(turns):
    image = np.zeros((200, 320), np.uint8)
    u, v = 250, 40
    image[v, u] = 255
    turned_image = np.rot90(image, turns)
    camera, turn = CAMERA.rot90(turns)
    assert camera.size == (turned_image.shape[1], turned_image.shape[0])
    assert camera.K[0, 1] == 0 and camera.K[1, 0] == 0 and np.allclose(camera.K[2], [0, 0, 1])
    # The camera point seen at the marked pixel's centre is seen at the marked pixel of the turned image.
    point = CAMERA.unproject(np.array([u + 0.5, v + 0.5]), 3.0)
    (row,), (col,) = np.nonzero(turned_image)
    np.testing.assert_allclose(camera.project(turn.transform(point))[0], [col + 0.5, row + 0.5], atol=1e-9)
    np.testing.assert_allclose(turn.R @ turn.R.T, np.eye(3), atol=1e-12)


def test_pose_composition_inverse_and_centre():
    a, b = _pose(0.4, 2, [1.0, 2.0, 3.0]), _pose(-0.7, 0, [0.0, -1.0, 0.5])
    np.testing.assert_allclose((a @ b).transform(POINT), a.transform(b.transform(POINT)))
    np.testing.assert_allclose((a @ a.inv()).matrix, np.eye(4), atol=1e-12)
    # The centre is where the camera frame's origin lies in the world: it maps to the camera origin.
    np.testing.assert_allclose(a.transform(a.center), 0, atol=1e-12)
    np.testing.assert_allclose(Pose.identity().matrix, np.eye(4))


QUARTER_TURN = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 degrees about z


def test_pose_from_rotation_and_translation_or_centre():
    pose = Pose.from_rt(QUARTER_TURN, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(pose.matrix, [[0, -1, 0, 1], [1, 0, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]])
    np.testing.assert_array_equal(pose.transform(np.array([1.0, 0.0, 0.0])), [1.0, 3.0, 3.0])  # R x = (0, 1, 0)
    # A camera at C = (1, 2, 3): t = -R C = -(-2, 1, 3); C maps to the camera's origin and is its centre.
    camera = Pose.from_center(QUARTER_TURN, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(camera.R, QUARTER_TURN)
    np.testing.assert_array_equal(camera.t, [2.0, -1.0, -3.0])
    np.testing.assert_array_equal(camera.transform(np.array([1.0, 2.0, 3.0])), [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(camera.center, [1.0, 2.0, 3.0])


def test_pose_from_a_pycolmap_rigid3d_keeps_its_convention():
    import cv2  # noqa: F401  (before pycolmap: the other order breaks cv2's PNG writing)
    import pycolmap

    rigid = pycolmap.Rigid3d(pycolmap.Rotation3d(QUARTER_TURN), np.array([1.0, 2.0, 3.0]))
    pose = Pose.from_rigid3d(rigid)
    np.testing.assert_array_equal(pose.matrix[3], [0, 0, 0, 1])
    np.testing.assert_allclose(pose.matrix, Pose.from_rt(QUARTER_TURN, [1.0, 2.0, 3.0]).matrix, atol=1e-15)
    x = np.array([0.3, -0.2, 3.0])
    np.testing.assert_allclose(pose.transform(x), rigid * x, atol=1e-15)  # x_b = R x_a + t, as pycolmap's


def test_pinhole_parameters_and_mean_focal_length():
    assert CAMERA.pinhole_params == [400.0, 410.0, 170.0, 95.0]  # [fx, fy, cx, cy]
    other = Camera(np.array([[800.0, 0.0, 320.0], [0.0, 810.0, 240.0], [0.0, 0.0, 1.0]]), 640, 480)
    assert PairGeometry(CAMERA, other, Pose.identity()).mean_focal_length == (400 + 410 + 800 + 810) / 4  # 605 px


def test_pair_geometry_from_views_and_swapped():
    world = np.array([0.5, 0.2, 6.0])
    cam0, cam1 = _pose(0.1, 1, [0.0, 0.0, 0.0]), _pose(-0.3, 1, [1.0, 0.0, 0.2])
    pair = PairGeometry.from_views(CAMERA, cam0, CAMERA.resized(160, 100), cam1)
    np.testing.assert_allclose(pair.T_0to1.transform(cam0.transform(world)), cam1.transform(world))
    swapped = pair.swapped()
    assert swapped.camera0 is pair.camera1 and swapped.camera1 is pair.camera0
    np.testing.assert_allclose(swapped.T_0to1.transform(cam1.transform(world)), cam0.transform(world))
