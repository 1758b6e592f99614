"""The scene model: covisibility counts by hand, conventions, empty scenes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from datagen.errors import BadInputError
from datagen.scene import Scene, View
from oetr.geometry.cameras import Camera, Pose


def _view(name, ids, t=(0.0, 0.0, 0.0)):
    T = np.eye(4)
    T[:3, 3] = t
    ids = np.asarray(ids, np.int64)
    return View(
        name, Path(name), Camera(np.eye(3), 10, 10), Pose(T), point3D_ids=ids, keypoints=np.zeros((len(ids), 2))
    )


def test_covisibility_counts_distinct_shared_points():
    views = [_view("a", [1, 2, 3, 3]), _view("b", [2, 3, 4]), _view("c", [5]), _view("d", [1, 5, 9])]
    pairs, counts = Scene("s", Path("."), views, "test").covisibility()
    # a-b share {2, 3} (3 seen twice by a counts once), a-d {1}, c-d {5}; b-c, b-d, a-c nothing.
    assert pairs.tolist() == [[0, 1], [0, 3], [2, 3]]
    assert counts.tolist() == [2, 1, 1]


def test_covisibility_without_sparse_points():
    pairs, counts = Scene("s", Path("."), [_view("a", []), _view("b", [])], "test").covisibility()
    assert pairs.shape == (0, 2) and counts.shape == (0,)


def test_views_are_sorted_and_camera_centre():
    scene = Scene("s", Path("."), [_view("b", []), _view("a", [], t=(1.0, 2.0, 3.0))], "test")
    assert [v.name for v in scene.views] == ["a", "b"]
    np.testing.assert_allclose(scene.view("a").cam_from_world.center, [-1, -2, -3])
    with pytest.raises(KeyError):
        scene.view("zzz")


def test_empty_scene_is_bad_input():
    with pytest.raises(BadInputError, match="scene s has no usable view") as err:
        Scene("s", Path("/data/s"), [], "test")
    assert err.value.reason == "empty-scene"


def test_view_without_depth_says_so():
    with pytest.raises(BadInputError, match="no dense depth"):
        _view("a", []).load_depth()
