"""Ground truth on real data from ../shared/data (skipped when absent)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from datagen.build.run import BuildSettings, run_build
from datagen.scene import View
from datagen.training_pairs.overlap import dense_overlap
from oetr.geometry.cameras import Camera, Pose
from oetr.geometry.visibility import sample_depth

pytestmark = pytest.mark.shared_data


def _records(out):
    return [json.loads(line) for line in (out / "pairs.jsonl").read_text().splitlines()]


def test_megadepth_sample_pair(shared_data, tmp_path):
    """Real, noisy MegaDepth depth: one pair, large scale change (README: indices 1474 and 1462)."""
    root = shared_data / "megadepth_sample"
    config = BuildSettings(
        source="megadepth",
        root=str(root),
        min_overlap=0.0,
        max_overlap=1.0,
        val_scenes=[],
        source_options={"scene_info": str(root / "sample.npz"), "trust_pickle": True},
    )
    manifest = run_build(config, tmp_path / "out", progress=False)
    (r,) = _records(tmp_path / "out")
    assert manifest["scenes"]["sample"]["candidate_method"] == "frustum"
    assert r["image0"] == "5122787062_7ef463a806_o.jpg" and r["size0"] == [1194, 1600]
    # Image 1 (landscape) sees the dome in image 0 almost whole; image 0 shows about a third of image 1.
    assert r["overlap0"] > 0.9 and 0.2 < r["overlap1"] < 0.45
    x0, y0, x1, y1 = r["box1"]
    assert 250 < x0 < 400 and 80 < y0 < 200 and 650 < x1 < 800 and 550 < y1 < 650
    assert r["scale_ratio"] > 2.5


def _seven_scenes(root):
    """7-Scenes frames as views of the *depth* camera (fx = fy = 585; depth is not registered to RGB)."""
    K = np.array([[585.0, 0, 320], [0, 585.0, 240], [0, 0, 1]])
    views, depths = [], []
    for pose in sorted(root.glob("seq-*/frame-*.pose.txt")):
        stem = pose.name.replace(".pose.txt", "")
        depth = cv2.imread(str(pose.with_name(f"{stem}.depth.png")), cv2.IMREAD_UNCHANGED).astype(np.float32)
        depth[depth == 65535] = 0  # invalid
        camera, cam_from_world = Camera(K, 640, 480), Pose(np.loadtxt(pose)).inv()  # the files hold world_from_cam
        views.append(View(f"{pose.parent.name}/{stem}", None, camera, cam_from_world))
        depths.append(depth / 1000.0)  # millimetres -> metres
    return views, depths


def test_seven_scenes_rgbd(shared_data):
    views, depths = _seven_scenes(shared_data / "7scenes_stairs")
    samples = [sample_depth(d, v.camera, 4) for v, d in zip(views, depths, strict=True)]
    overlap = np.eye(len(views))
    for i in range(len(views)):
        for j in range(len(views)):
            if i != j:
                overlap[i, j] = dense_overlap(
                    views[i],
                    views[j],
                    samples[i],
                    samples[j],
                    depths[i],
                    depths[j],
                    BuildSettings("", "").depth_tolerance,
                ).overlap0
    same_sequence = np.kron(np.eye(4), np.ones((3, 3))).astype(bool)
    assert overlap[same_sequence].min() > 0.75  # consecutive frames of one sequence
    assert overlap[~same_sequence].max() < 0.6
    assert overlap[:3, 9:].max() < 0.1  # sequences 1 and 4 barely see each other (README: down to 0.03)


def test_maupertuis_sparse(shared_data, tmp_path):
    """A real COLMAP text model without depth: sparse ground truth."""
    config = BuildSettings(
        source="colmap",
        root=str(shared_data / "maupertuis_colmap"),
        min_overlap=0.0,
        max_overlap=1.0,
        pairs_per_scene=0,
    )
    manifest = run_build(config, tmp_path / "out", progress=False)
    records = _records(tmp_path / "out")
    assert manifest["scenes"]["maupertuis_colmap"]["gt"] == "sparse" and len(records) == 6
    for r in records:
        assert r["gt"] == "sparse" and 0.3 < r["overlap"] <= 1.0
        for k in "01":
            x0, y0, x1, y1 = r[f"box{k}"]
            assert 0 <= x0 < x1 <= 1919 and 0 <= y0 < y1 <= 1079
            assert (x1 - x0) * (y1 - y0) > 0.2 * 1919 * 1079
