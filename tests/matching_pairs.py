"""Image pairs with known geometry for the matching tests: textures zoomed analytically, and rendered
views with exact depth and ground-truth overlap boxes from depth reprojection."""

from __future__ import annotations

import cv2
import numpy as np

from datagen.synth.cameras import intrinsics, look_at
from datagen.synth.render import Renderer
from datagen.synth.textures import TextureBank
from datagen.synth.world import random_world
from oetr.eval.pair_stream import Pair
from oetr.geometry.cameras import Camera, PairGeometry
from oetr.geometry.visibility import depth_overlap


def texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """``(size, size, 3)`` uint8 multi-scale coloured noise: corners and blobs at every scale."""
    image = np.zeros((size, size, 3), np.float32)
    for sigma, weight in ((1.0, 0.25), (2.5, 0.35), (6.0, 0.5), (16.0, 0.6)):
        noise = cv2.GaussianBlur(rng.normal(0, 1, (size, size, 3)).astype(np.float32), (0, 0), sigma)
        image += weight * noise / noise.std()
    return (np.clip(0.5 + 0.12 * image, 0, 1) * 255 + 0.5).astype(np.uint8)


def zoom_pair(size: int = 640, window: tuple[int, int] = (320, 240), factor: int = 2, seed: int = 0):
    """Image 0: a texture shrunk ``factor`` times (``factor`` divides ``size``); image 1: a ``window``
    ``(W, H)`` of it at full resolution. Returns both and the window offset; the truth in COLMAP
    pixels is ``x1 = factor * x0 - offset``."""
    tex = texture(np.random.default_rng(seed), size)
    image0 = cv2.resize(tex, (size // factor, size // factor), interpolation=cv2.INTER_AREA)
    offset = np.array([size // 4, size // 3])
    image1 = np.ascontiguousarray(tex[offset[1] : offset[1] + window[1], offset[0] : offset[0] + window[0]])
    return image0, image1, offset


def render_scale_pair(
    seed: int, distance_ratio: float = 5.0, size: tuple[int, int] = (480, 360), near: float = 5.0
) -> Pair:
    """Two views of a random synthetic world aimed at one point, the second ``distance_ratio`` times
    farther away and 10-25 degrees around it, so that the overlap scale ratio is about that ratio."""
    rng = np.random.default_rng(seed)
    textures = TextureBank.procedural(6, rng, size=256)
    world = random_world(rng, len(textures))
    renderer = Renderer(world, textures)
    target = np.asarray(world.focus) + rng.uniform(-1, 1, 3) * [2.0, 1.0, 0.5]
    azimuth0 = np.radians(rng.uniform(-120, -60))
    azimuth1 = azimuth0 + np.radians(rng.choice([-1, 1]) * rng.uniform(10, 25))
    elevation = np.radians(rng.uniform(15, 30))

    def eye(distance: float, azimuth: float) -> np.ndarray:
        direction = [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)]
        return target + distance * np.array(direction)

    camera = Camera(intrinsics(*size, 50.0), *size)
    T0, T1 = look_at(eye(near, azimuth0), target), look_at(eye(near * distance_ratio, azimuth1), target)
    image0, depth0 = renderer.render(camera, T0, rng=rng)
    image1, depth1 = renderer.render(camera, T1, rng=rng)
    geometry = PairGeometry.from_views(camera, T0, camera, T1)
    # The package's own ground truth (the test pairs then have the boxes datagen would write).
    _, _, box0, box1 = depth_overlap(depth0, depth1, geometry, rel_tol=0.02)
    return Pair(f"scale-{seed}", "image0", "image1", image0, image1, geometry, box0, box1)
