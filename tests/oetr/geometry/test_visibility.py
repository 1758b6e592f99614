"""The ground-truth overlap core (oetr.geometry.visibility.samples_overlap) and its two callers: oetr's
``depth_overlap`` (from depth maps) and datagen's ``dense_overlap`` (from views and cached samples)."""

from __future__ import annotations

import numpy as np
import pytest
from exact_overlap import exact_overlap

from datagen.scene import View
from datagen.synth.cameras import intrinsics, look_at
from datagen.synth.render import Renderer
from datagen.synth.textures import TextureBank
from datagen.synth.world import Primitive, World
from datagen.training_pairs.overlap import dense_overlap
from oetr.geometry.boxes import box_iou
from oetr.geometry.cameras import Camera, PairGeometry, Pose
from oetr.geometry.visibility import depth_overlap, sample_depth, samples_overlap

CAMERA = Camera(np.array([[100.0, 0, 100], [0, 100.0, 50], [0, 0, 1]]), 200, 100)


def shifted(tx: float) -> PairGeometry:
    """Two of :data:`CAMERA`, camera 1 at ``x = tx`` beside camera 0, same orientation."""
    return PairGeometry(CAMERA, CAMERA, Pose.from_rt(np.eye(3), [-tx, 0.0, 0.0]))


def test_a_sideways_step_of_half_the_view_over_a_wall():
    """A fronto-parallel wall at depth 10: stepping 10 to the right moves it by f * 10 / 10 = 100 px,
    half the image. Image 0's right half is image 1's left half."""
    wall = np.full((100, 200), 10.0, np.float32)
    overlap0, overlap1, box0, box1 = depth_overlap(wall, wall, shifted(10.0), rel_tol=0.02)
    assert overlap0 == overlap1 == 0.5
    np.testing.assert_array_equal(box0, [100, 0, 200, 100])
    np.testing.assert_array_equal(box1, [0, 0, 100, 100])
    # A crop of image 1 (its left quarter): image 0 sees it in [100, 150); all of the crop is seen.
    crop = (0, 0, 50, 100)
    overlap0, overlap1, box0, box1 = depth_overlap(wall, wall, shifted(10.0), 0.02, region1=crop)
    assert (overlap0, overlap1) == (0.25, 1.0)
    np.testing.assert_array_equal(box0, [100, 0, 150, 100])
    np.testing.assert_array_equal(box1, [0, 0, 50, 100])


def test_depth_inconsistency_and_invalid_depth():
    """The same step, but image 1 sees a wall 5 % nearer (beyond the 2 % tolerance) and has no depth on
    its bottom half: nothing of image 0 is consistent; image 1's valid samples are half as many."""
    wall = np.full((100, 200), 10.0, np.float32)
    nearer = np.full((100, 200), 9.5, np.float32)
    nearer[50:] = 0
    overlap0, overlap1, box0, box1 = depth_overlap(wall, nearer, shifted(10.0), 0.02)
    assert overlap0 == overlap1 == 0.0 and box0 is None and box1 is None
    nothing = np.zeros_like(wall)
    assert depth_overlap(nothing, wall, shifted(0.0), 0.02)[:3] == (0.0, 0.0, None)


@pytest.mark.parametrize(("stride", "crops"), [(1, False), (3, False), (2, True)])
def test_datagen_and_oetr_give_the_same_overlap(stride, crops):
    """A rendered pair (a ground plane and a box, two cameras): datagen's dense_overlap, oetr's
    depth_overlap and the core itself, bit for bit, and what they give against ray casting's exact truth."""
    world = World(
        [Primitive("plane", (60.0, 60.0, 0.0), (0.0, 0.0, 0.0)), Primitive("box", (3, 0.3, 3), (1.5, -2, 1.5))]
    )
    renderer = Renderer(world, TextureBank.procedural(1, np.random.default_rng(0), size=16))
    camera0, camera1 = Camera(intrinsics(200, 150, 60.0), 200, 150), Camera(intrinsics(120, 160, 60.0), 120, 160)
    T0 = look_at(np.array([0.0, -0.5, 12.0]), np.array([0.0, 0.0, 0.0]), up=(0.0, 1.0, 0.0))
    T1 = look_at(np.array([2.0, -7.0, 2.0]), np.array([0.0, 0.0, 0.0]))
    v0, v1 = View("a", None, camera0, T0), View("b", None, camera1, T1)
    d0, d1 = renderer.depth(v0.camera, v0.cam_from_world), renderer.depth(v1.camera, v1.cam_from_world)
    region0, region1 = ((21, 11, 179, 139), (0, 31, 101, 160)) if crops else (None, None)  # odd: cells are clipped
    s0, s1 = sample_depth(d0, camera0, stride, region0), sample_depth(d1, camera1, stride, region1)
    ours = dense_overlap(v0, v1, s0, s1, d0, d1, 0.02, region0, region1)
    geometry = PairGeometry.from_views(camera0, T0, camera1, T1)
    theirs = depth_overlap(d0, d1, geometry, 0.02, stride, region0, region1)
    core = samples_overlap(s0, s1, d0, d1, geometry, 0.02, region0, region1)
    assert 0.05 < ours.overlap0 < 0.95 and ours.gt == "dense"
    for result in (theirs, core):
        assert (ours.overlap0, ours.overlap1) == result[:2]
        np.testing.assert_array_equal(ours.box0, result[2])
        np.testing.assert_array_equal(ours.box1, result[3])
    views = ((v0, v1, ours.overlap0, ours.box0, region0), (v1, v0, ours.overlap1, ours.box1, region1))
    for view, other, overlap, box, region in views:
        truth = exact_overlap(renderer, view, other)
        # Inside the crop, and inside the exact box give or take a cell (a sample stands for its cell).
        crop = region or (0, 0, view.camera.width, view.camera.height)
        assert np.all(box[:2] >= np.maximum(crop[:2], truth.box[:2] - stride)), (box, crop, truth.box)
        assert np.all(box[2:] <= np.minimum(crop[2:], truth.box[2:] + stride)), (box, crop, truth.box)
        if region is None:  # whole views: the exact share, and at stride 1 the exact box (coarser grids miss slivers)
            assert truth.strict - 0.02 < overlap < truth.loose + 0.02, (overlap, truth)
            assert stride > 1 or float(box_iou(box, truth.box)) > 0.97, (box, truth.box)
