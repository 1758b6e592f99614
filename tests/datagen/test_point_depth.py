"""Depth interpolated from SfM points (datagen.point_depth): exact on planes, invalid where it cannot be trusted,
and the colmap source's ``depth="points"`` labelling a build with it."""

from __future__ import annotations

import json

import numpy as np
import pytest
from source_layouts import colmap_workspace

from datagen.point_depth import interpolated_depth
from datagen.sources import open_source

W, H, F = 640, 480, 500.0


def _plane_depth(x: np.ndarray) -> np.ndarray:
    """z of the plane z = 3 + 0.5 X (tilted about the y axis) seen through K = [[F, 0, W/2], [0, F, H/2]]:
    z = 3 / (1 - 0.5 (x - W/2) / F)."""
    return 3 / (1 - 0.5 * (x - W / 2) / F)


def test_a_plane_is_interpolated_exactly_between_its_points():
    rng = np.random.default_rng(0)
    xy = rng.uniform([0, 0], [W, H], (400, 2))
    depth = interpolated_depth(xy, _plane_depth(xy[:, 0]), (W, H))
    assert depth.shape == (H, W) and depth.dtype == np.float32
    valid = depth > 0
    assert valid.mean() > 0.9  # the hull of 400 random points
    u = np.broadcast_to(np.arange(W) + 0.5, (H, W))  # pixel centres
    np.testing.assert_allclose(depth[valid], _plane_depth(u)[valid], rtol=3e-3)  # the grid's resizing only


def test_outside_the_hull_and_across_long_or_deep_triangles_is_invalid():
    # A square of points in the left half: nothing right of it is valid.
    xs, ys = np.meshgrid(np.linspace(20, 300, 8), np.linspace(20, 460, 10))
    xy = np.stack([xs.ravel(), ys.ravel()], axis=1)
    depth = interpolated_depth(xy, np.full(len(xy), 2.0), (W, H))
    assert (depth[:, 330:] == 0).all() and (depth[100:400, 40:280] == 2.0).all()
    # Three far-apart points make triangles longer than a quarter of the long side: nothing is trusted.
    far = np.array([[10.0, 10.0], [630.0, 10.0], [320.0, 470.0], [320.0, 200.0]])
    assert not interpolated_depth(far, np.full(4, 2.0), (W, H)).any()
    assert interpolated_depth(far, np.full(4, 2.0), (W, H), max_edge=1.0).any()
    # Two depth layers side by side: triangles spanning both (ratio 4 > 1.5) are dropped, the layers stay.
    layered = np.where(xy[:, 0] < 160, 1.0, 4.0)
    depth = interpolated_depth(xy, layered, (W, H))
    assert (depth[100:400, 40:100] == 1.0).all() and (depth[100:400, 200:280] == 4.0).all()
    assert not depth[100:400, 150:165].any()


@pytest.mark.parametrize("xy", [np.zeros((2, 2)), np.array([[1.0, 1.0], [2.0, 2.0], [3.0, 3.0], [4.0, 4.0]])])
def test_too_few_or_collinear_points_give_no_depth(xy):
    assert not interpolated_depth(xy, np.ones(len(xy)), (W, H)).any()


def test_invalid_depths_and_points_outside_the_image_are_ignored():
    rng = np.random.default_rng(1)
    xy = rng.uniform([0, 0], [W, H], (200, 2))
    z = np.full(200, 2.0)
    bad_xy, bad_z = np.array([[-50.0, 10.0], [100.0, 100.0], [200.0, 200.0]]), np.array([9.0, np.nan, -1.0])
    depth = interpolated_depth(np.concatenate([xy, bad_xy]), np.concatenate([z, bad_z]), (W, H))
    assert set(np.unique(depth)) <= {0.0, 2.0}


def test_colmap_source_with_point_depth_builds_points_ground_truth(synthetic_root, tmp_path):
    from datagen.build.run import run_build
    from datagen.config import BuildSettings

    ws = colmap_workspace(synthetic_root, tmp_path / "ws", text=False, with_depth=False)
    scene = open_source("colmap", ws, depth="points").load_scene("ws")
    assert scene.has_dense_depth and all(v.depth_format == "points" for v in scene.views)
    truth = open_source("megadepth", synthetic_root).load_scene("synth000")
    for view, true in zip(scene.views, truth.views, strict=True):
        depth, exact = view.load_depth(), true.load_depth()
        both = (depth > 0) & (exact > 0)
        assert both.mean() > 0.3
        assert np.median(np.abs(depth[both] / exact[both] - 1)) < 0.05  # interpolated between exact points
    config = BuildSettings(source="colmap", root=str(ws), source_options={"depth": "points"}, pairs_per_scene=6)
    manifest = run_build(config, tmp_path / "shards", progress=False)
    assert manifest["pairs"] > 0
    records = [json.loads(line) for line in (tmp_path / "shards" / "pairs.jsonl").read_text().splitlines()]
    assert {r["gt"] for r in records} == {"points"} and all(r["depth_tolerance"] == 0.02 for r in records)
