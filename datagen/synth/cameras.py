"""Camera placement for synthetic scenes: many distances, so that overlap scale ratios reach 4+."""

from __future__ import annotations

import numpy as np

from datagen.synth.world import World
from oetr.geometry.cameras import Camera, Pose

# (W, H) choices: landscape and portrait, as in photo collections.
IMAGE_SHAPES = ((4, 3), (3, 4), (3, 2), (2, 3), (16, 9), (1, 1))


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0), roll: float = 0.0) -> Pose:
    """The cam_from_world of a camera at ``eye`` looking at ``target`` (x right, y down)."""
    forward = np.asarray(target, float) - np.asarray(eye, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c, s = np.cos(roll), np.sin(roll)
    right, down = c * right + s * down, -s * right + c * down
    return Pose.from_center(np.stack([right, down, forward]), eye)


def intrinsics(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """Pinhole K with square pixels and the principal point at the image centre."""
    f = width / 2 / np.tan(np.radians(hfov_deg) / 2)
    return np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])


def random_cameras(
    rng: np.random.Generator, world: World, n: int, long_side: int = 640, distance: tuple[float, float] = (3.0, 24.0)
) -> list[tuple[Camera, Pose]]:
    """``n`` cameras (with their ``cam_from_world``) around the world's focus, facing it from the open (-y) side.

    Distances are log-uniform in ``distance`` (a ratio of 8 by default) and fields of view vary
    from 35 to 75 degrees, so the same surface appears at very different scales in different views.
    """
    cameras = []
    focus = np.asarray(world.focus)
    for _ in range(n):
        d = float(np.exp(rng.uniform(*np.log(distance))))
        azimuth = np.radians(rng.uniform(-150, -30))
        elevation = np.radians(rng.uniform(8, 40))
        eye = focus + d * np.array(
            [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)]
        )
        eye[2] = max(eye[2], 0.4)
        target = focus + rng.uniform(-1, 1, 3) * np.array([world.radius * 0.6, world.radius * 0.4, 1.0])
        target[2] = max(target[2], 0.3)
        aspect = IMAGE_SHAPES[int(rng.integers(len(IMAGE_SHAPES)))]
        scale = long_side / max(aspect)
        width, height = round(aspect[0] * scale), round(aspect[1] * scale)
        K = intrinsics(width, height, float(rng.uniform(35, 75)))
        cameras.append((Camera(K, width, height), look_at(eye, target, roll=float(rng.normal(0, 0.05)))))
    return cameras


def planar_cameras(
    rng: np.random.Generator,
    world: World,
    n: int,
    long_side: int = 640,
    distance: tuple[float, float] = (0.7, 5.6),
    max_tilt_deg: float = 50.0,
    max_roll_deg: float = 45.0,
) -> list[tuple[Camera, Pose]]:
    """``n`` cameras (with their ``cam_from_world``) facing the plane of :func:`datagen.synth.world.planar_world`.

    Each looks at a random point of the plane's central region from a distance log-uniform in
    ``distance`` (a ratio of 8 by default: zooms up to 8 between views), with its axis tilted from
    the plane's normal by up to ``max_tilt_deg`` (strong perspective) and rolled about it by up to
    ``max_roll_deg`` either way (in-plane rotation).
    """
    cameras = []
    half = world.radius
    for _ in range(n):
        d = float(np.exp(rng.uniform(*np.log(distance))))
        target = np.array([rng.uniform(-0.5, 0.5) * half, 0.0, rng.uniform(-0.5, 0.5) * half])
        tilt, azimuth = np.radians(rng.uniform(0, max_tilt_deg)), rng.uniform(0, 2 * np.pi)
        # The plane faces -y: straight on, a camera sits at target - d * y.
        direction = np.array([np.sin(tilt) * np.cos(azimuth), -np.cos(tilt), np.sin(tilt) * np.sin(azimuth)])
        aspect = IMAGE_SHAPES[int(rng.integers(len(IMAGE_SHAPES)))]
        scale = long_side / max(aspect)
        width, height = round(aspect[0] * scale), round(aspect[1] * scale)
        K = intrinsics(width, height, float(rng.uniform(40, 65)))
        roll = np.radians(rng.uniform(-max_roll_deg, max_roll_deg))
        cameras.append((Camera(K, width, height), look_at(target + d * direction, target, roll=roll)))
    return cameras
