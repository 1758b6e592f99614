"""Real data from ../shared/data (skipped when absent): conventions as its README states them."""

from __future__ import annotations

import numpy as np
import pytest

from datagen.sources import open_source
from oetr.geometry.pinhole import project, transform

pytestmark = pytest.mark.shared_data


def test_megadepth_sample_scene_info(shared_data):
    root = shared_data / "megadepth_sample"
    source = open_source("megadepth", root, scene_info=root / "sample.npz", trust_pickle=True)
    scene = source.load_scene("sample")
    assert [v.name for v in scene.views] == ["5122787062_7ef463a806_o.jpg", "8583256543_96562c14f2_o.jpg"]
    v0, v1 = scene.view("5122787062_7ef463a806_o.jpg"), scene.view("8583256543_96562c14f2_o.jpg")
    assert v0.camera.size == (1194, 1600) and v1.camera.size == (1242, 827)
    assert v0.load_depth().shape == (1600, 1194) and v1.load_depth().shape == (827, 1242)
    assert v0.load_image().shape == (1600, 1194, 3)
    with np.load(root / "sample.npz", allow_pickle=True) as data:
        poses, intrinsics = data["poses"], data["intrinsics"]
    np.testing.assert_allclose(v0.cam_from_world.matrix, poses[1474])
    np.testing.assert_allclose(v1.camera.K, intrinsics[1462])
    # The README's T_0to1 = poses[1462] @ inv(poses[1474]); check with a depth reprojection that
    # lands inside image 1 and agrees with its depth where the surfaces are shared.
    T01 = (v1.cam_from_world @ v0.cam_from_world.inv()).matrix
    np.testing.assert_allclose(T01, poses[1462] @ np.linalg.inv(poses[1474]))
    depth0, depth1 = v0.load_depth(), v1.load_depth()
    ys, xs = np.nonzero(depth0[::8, ::8] > 0)
    xy0 = np.stack([xs * 8 + 0.5, ys * 8 + 0.5], -1)
    d0 = depth0[ys * 8, xs * 8]
    from oetr.geometry.pinhole import unproject

    xy1, z1 = project(transform(T01, unproject(xy0, d0, v0.camera.K)), v1.camera.K)
    inside = (z1 > 0) & (xy1[:, 0] >= 0) & (xy1[:, 0] < 1242) & (xy1[:, 1] >= 0) & (xy1[:, 1] < 827)
    d1 = depth1[xy1[inside, 1].astype(int), xy1[inside, 0].astype(int)]
    consistent = (d1 > 0) & (np.abs(d1 - z1[inside]) < 0.05 * z1[inside])
    assert inside.sum() > 1000 and consistent.mean() > 0.5


def test_megadepth_sample_without_trust_is_refused(shared_data):
    from datagen.errors import BadInputError

    root = shared_data / "megadepth_sample"
    with pytest.raises(BadInputError, match="pickled"):
        open_source("megadepth", root, scene_info=root / "sample.npz").load_scene("sample")


def test_maupertuis_colmap_text_model(shared_data):
    scene = open_source("colmap", shared_data / "maupertuis_colmap").load_scene("maupertuis_colmap")
    assert [v.name for v in scene.views] == ["00.jpg", "01.jpg", "02.jpg", "03.jpg"]
    assert len(scene.point3D_ids) == 1039 and not scene.has_dense_depth
    for view in scene.views:
        assert view.camera.size == (1919, 1079)
        np.testing.assert_allclose(view.camera.K, [[1847.53, 0, 959.5], [0, 1847.53, 539.5], [0, 0, 1]])
    # images.txt line of 03.jpg: qw qx qy qz tx ty tz = cam_from_world.
    qw, qx, qy, qz = 0.860298, 0.0113506, 0.344769, 0.375358
    R = np.array(
        [
            [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
            [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
            [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)],
        ]
    )
    v3 = scene.view("03.jpg")
    np.testing.assert_allclose(v3.cam_from_world.R, R / np.cbrt(np.linalg.det(R)), atol=1e-5)
    np.testing.assert_allclose(v3.cam_from_world.t, [-7.96417, -4.99505, 4.3645])
    # Sparse observations reproject to within a few pixels (mean reprojection error ~0.34 px).
    xyz = dict(zip(scene.point3D_ids.tolist(), scene.points3D, strict=True))
    for view in scene.views:
        xy, z = view.camera.project(view.cam_from_world.transform(np.array([xyz[i] for i in view.point3D_ids])))
        err = np.linalg.norm(xy - view.keypoints, axis=1)
        assert (z > 0).all() and np.median(err) < 1.0
    pairs, counts = scene.covisibility()
    assert len(pairs) == 6 and counts.min() > 100
