"""The renderer against analytic geometry: depth of a tilted plane, and the plane homography through depth and pose."""

from __future__ import annotations

import numpy as np

from datagen.synth.cameras import intrinsics, look_at
from datagen.synth.render import Renderer
from datagen.synth.textures import TextureBank
from datagen.synth.world import Primitive, World
from oetr.geometry.cameras import Camera, Pose
from oetr.geometry.pinhole import pixel_centers, project, transform, unproject

PLANE_NORMAL_PITCH = 0.3  # radians; tilted, so that depth varies across the image


def _plane_world():
    plane = Primitive("plane", (200.0, 200.0, 0.0), (0.0, 0.0, 0.0), pitch=PLANE_NORMAL_PITCH)
    return World([plane]), plane.rotation()[:, 2]


def _cameras():
    K0, K1 = intrinsics(160, 120, 60.0), intrinsics(90, 130, 45.0)
    T0 = look_at(np.array([1.0, -8.0, 6.0]), np.array([0.5, 0.0, 0.0])).matrix
    T1 = look_at(np.array([-3.0, -5.0, 3.0]), np.array([0.0, 1.0, 0.5]), roll=0.1).matrix
    return (K0, T0, 160, 120), (K1, T1, 90, 130)


def test_depth_matches_analytic_ray_plane_intersection():
    world, normal = _plane_world()
    renderer = Renderer(world, TextureBank.procedural(1, np.random.default_rng(0), size=64))
    for K, T, w, h in _cameras():
        depth = renderer.depth(Camera(K, w, h), Pose(T))
        # Ray through each pixel centre: o + s * d with d = R^T K^-1 [x, y, 1] (camera z = 1),
        # so s is the z-depth. Plane: n . X = 0.
        origin = -T[:3, :3].T @ T[:3, 3]
        xy = pixel_centers(w, h)
        d = (np.concatenate([xy, np.ones((h, w, 1))], -1) @ np.linalg.inv(K).T) @ T[:3, :3]
        s = -(origin @ normal) / (d @ normal)
        expected = np.where(s > 0, s, 0)
        assert (depth > 0).mean() > 0.5
        np.testing.assert_allclose(depth, expected, rtol=2e-5, atol=1e-5)


def test_pixel_through_depth_and_pose_lands_on_the_plane_homography():
    world, normal = _plane_world()
    renderer = Renderer(world, TextureBank.procedural(1, np.random.default_rng(0), size=64))
    (K0, T0, w0, h0), (K1, T1, _, _) = _cameras()
    depth0 = renderer.depth(Camera(K0, w0, h0), Pose(T0))
    xy0 = pixel_centers(w0, h0, stride=7)
    d0 = depth0[xy0[..., 1].astype(int), xy0[..., 0].astype(int)]
    assert (d0 > 0).all()
    xy1, z1 = project(transform((Pose(T1) @ Pose(T0).inv()).matrix, unproject(xy0, d0, K0)), K1)
    # Analytic: the plane n.X = 0 is n0 . x_cam = d0 in camera 0 (n0 = R0 n, d0 = n0 . t0), so
    # x1 = R x + t = (R + t n0^T / d0) x and H = K1 (R + t n0^T / d0) K0^-1.
    T01 = (Pose(T1) @ Pose(T0).inv()).matrix
    n0 = T0[:3, :3] @ normal
    dist0 = n0 @ T0[:3, 3]
    H = K1 @ (T01[:3, :3] + np.outer(T01[:3, 3], n0) / dist0) @ np.linalg.inv(K0)
    ph = np.concatenate([xy0, np.ones((*xy0.shape[:2], 1))], -1) @ H.T
    expected = ph[..., :2] / ph[..., 2:]
    assert (z1 > 0).all()
    assert np.abs(xy1 - expected).max() < 1e-2  # sub-pixel (float32 depth limits it to ~1e-4 px)
