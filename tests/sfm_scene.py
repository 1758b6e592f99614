"""A synthetic scene for the reconstruction tests: 3D points seen by cameras on an arc, exact keypoints
(plus a little noise) by projection, matches from shared points, and blank images of the right size."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from datagen.synth.cameras import intrinsics, look_at
from oetr.geometry.cameras import Camera, Pose

WIDTH, HEIGHT = 320, 240


@dataclass
class SfmScene:
    """``images_dir`` with one blank image per view; ``keypoints`` ``{name: (N, 2)}`` in COLMAP pixels;
    ``matches`` ``{(name0, name1): (M, 2)}`` for every pair of views; ``ground_truth`` ``{name: (Camera,
    cam_from_world)}``; ``points`` ``(P, 3)`` world points."""

    images_dir: Path
    keypoints: dict[str, np.ndarray]
    matches: dict[tuple[str, str], np.ndarray]
    ground_truth: dict[str, tuple[Camera, Pose]]
    points: np.ndarray


def make_scene(
    root: Path, views: int = 8, num_points: int = 600, noise_px: float = 0.2, seed: int = 0, folders: int = 1
) -> SfmScene:
    """Cameras 4 units from the origin on a 70-degree arc (slightly above and below it) looking at points in
    a 3 x 2 x 1 box; views go round-robin into ``folders`` sub-folders (``f0/``, ``f1/`` ...) when above 1."""
    rng = np.random.default_rng(seed)
    points = rng.uniform([-1.5, -1.0, -0.5], [1.5, 1.0, 0.5], (num_points, 3))
    camera = Camera(intrinsics(WIDTH, HEIGHT, 60.0), WIDTH, HEIGHT)
    images_dir = root / "images"
    keypoints, observed, ground_truth = {}, {}, {}
    for i in range(views):
        angle = np.radians(-35 + 70 * i / (views - 1))
        eye = [4 * np.sin(angle), 0.4 * np.cos(3 * angle), -4 * np.cos(angle)]
        pose = look_at(np.array(eye), np.zeros(3), up=(0.0, -1.0, 0.0))
        xy, z = camera.project(pose.transform(points))
        visible = np.flatnonzero((z > 0) & camera.contains(xy))
        name = f"f{i % folders}/view{i}.png" if folders > 1 else f"view{i}.png"
        (images_dir / name).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(images_dir / name), np.zeros((HEIGHT, WIDTH, 3), np.uint8))
        keypoints[name] = xy[visible] + rng.normal(0.0, noise_px, (len(visible), 2))
        observed[name] = {int(p): k for k, p in enumerate(visible)}
        ground_truth[name] = (camera, pose)
    names = list(keypoints)
    matches = {}
    for a, name0 in enumerate(names):
        for name1 in names[a + 1 :]:
            shared = sorted(observed[name0].keys() & observed[name1].keys())
            matches[name0, name1] = np.array([[observed[name0][p], observed[name1][p]] for p in shared], np.int64)
    return SfmScene(images_dir, keypoints, matches, ground_truth, points)
