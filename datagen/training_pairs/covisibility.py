"""Candidate pairs: the cheap prefilter that keeps dense scoring to pairs that can overlap.

With sparse SfM points, candidates are the view pairs sharing at least ``min_covisible`` points,
found from the observations (cost grows with the observations, not with the square of the views);
their proxy overlap is D2-Net's ``shared / min(points_i, points_j)``. Without sparse points, a
frustum test on coarse depth samples (camera i's surface points falling in front of and inside
camera j) gives the candidates and the proxy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datagen.errors import BadInputError, SkipCounter
from datagen.scene import Scene
from oetr.geometry.visibility import sample_depth

FRUSTUM_SAMPLES = 24  # coarse samples along the long side for the frustum fallback


@dataclass(frozen=True)
class Candidates:
    """``pairs`` ``(M, 2)`` view indices ``i < j``; ``covisible`` ``(M,)`` shared sparse points
    (0 when unknown); ``proxy`` ``(M,)`` cheap overlap estimate in [0, 1] used for pre-sampling."""

    pairs: np.ndarray
    covisible: np.ndarray
    proxy: np.ndarray
    method: str

    def __len__(self) -> int:
        return len(self.pairs)


def candidate_pairs(scene: Scene, min_covisible: int = 10, skips: SkipCounter | None = None) -> Candidates:
    """Candidate pairs of a scene (see the module docstring).

    Raises ``BadInputError`` when the scene has neither sparse points nor dense depth.
    """
    if any(len(v.point3D_ids) for v in scene.views):
        pairs, counts = scene.covisibility()
        keep = counts >= min_covisible
        pairs, counts = pairs[keep], counts[keep]
        points = np.array([len(np.unique(v.point3D_ids)) for v in scene.views])
        proxy = counts / np.maximum(np.minimum(points[pairs[:, 0]], points[pairs[:, 1]]), 1)
        return Candidates(pairs, counts, proxy, "sparse-points")
    if scene.has_dense_depth:
        return frustum_candidates(scene, skips if skips is not None else SkipCounter())
    raise BadInputError(
        scene.root,
        f"scene {scene.id} has no sparse points and no dense depth: nothing to compute overlaps from",
        "no-geometry",
    )


def frustum_candidates(scene: Scene, skips: SkipCounter) -> Candidates:
    """Pairs where coarse depth samples of either view land in front of and inside the other.

    Reads every depth map once; the test itself is vectorised over all other views.
    """
    world: dict[int, np.ndarray] = {}
    for i, view in enumerate(scene.views):
        if not view.has_depth:
            continue
        try:
            depth = view.load_depth()
        except BadInputError as e:
            skips.skip(e)
            continue
        stride = max(1, max(view.camera.size) // FRUSTUM_SAMPLES)
        points = sample_depth(depth, view.camera, stride).points.astype(np.float64)
        pose = view.cam_from_world
        world[i] = (points - pose.t) @ pose.R  # x_world = R^T (x_cam - t), row-vector form
    # Every view at once (one matrix product per source view): stacked poses and cameras.
    R = np.stack([v.cam_from_world.R for v in scene.views])
    t = np.stack([v.cam_from_world.t for v in scene.views])
    K = np.stack([v.camera.K for v in scene.views])
    size = np.array([v.camera.size for v in scene.views], np.float64)
    has = np.zeros(len(scene.views), bool)
    has[list(world)] = True
    inside = np.zeros((len(scene.views), len(scene.views)))
    for i, points in world.items():
        if not len(points):
            continue
        cam = np.einsum("vab,nb->vna", R, points) + t[:, None]  # (V, N, 3) in every camera
        z = cam[..., 2]
        pix = np.einsum("vab,vnb->vna", K, cam)
        with np.errstate(divide="ignore", invalid="ignore"):
            x, y = pix[..., 0] / z, pix[..., 1] / z
        ok = (z > 0) & (x >= 0) & (x < size[:, None, 0]) & (y >= 0) & (y < size[:, None, 1])
        inside[i] = ok.mean(axis=1) * has
        inside[i, i] = 0
    proxy = np.minimum(inside, inside.T)
    rows, cols = np.nonzero(np.triu(proxy, k=1) > 0)
    pairs = np.stack([rows, cols], axis=1).astype(np.int64)
    return Candidates(pairs, np.zeros(len(pairs), np.int64), proxy[rows, cols], "frustum")
