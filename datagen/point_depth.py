"""Per-view depth interpolated from the SfM points the view observes, for scenes without dense depth.

The sparse ground truth (the tight box of the covisible points' observations,
:func:`datagen.training_pairs.overlap.sparse_overlap`) only reaches where SfM triangulated points, so it is biased small
wherever matching found little texture. A depth map interpolated between the view's observed points lets the dense
path (:func:`datagen.training_pairs.overlap.dense_overlap`: reprojection both ways, a relative depth test) decide
visibility pixel by pixel between them as well.

Definition (:func:`interpolated_depth`): the view's observations ``(x, y)`` with their z-depth ``z`` (in the view's
camera) are triangulated (Delaunay, in the image); inside a triangle, *inverse* depth is interpolated linearly
(barycentric in pixel coordinates: exact on any plane, since ``1 / z`` is affine in the image of a plane). A triangle
is trusted, and its pixels valid, only when its longest side is at most :data:`MAX_EDGE` of the image's long side
(a side longer than that spans a region where SfM saw nothing, which may be sky or another surface) and its
vertices' depths are within a ratio of :data:`MAX_DEPTH_RATIO` (a wider spread is an occlusion edge, across which
interpolation makes surfaces that are not there). Pixels outside every trusted triangle are invalid (0). The map is
computed on a grid of pixel centres :data:`GRID` px apart (COLMAP pixels: centre of pixel ``(u, v)`` at
``(u + 0.5, v + 0.5)``) and resized to the image (inverse depth bilinear, normalised by the valid samples' weight;
validity nearest): a map is a few
milliseconds, and the labelling grid of a build is coarser still (about 200 samples on the long side).
"""

from __future__ import annotations

import cv2
import numpy as np

POINTS = "points"  # the depth format (and ground-truth kind) of depth interpolated from points
MAX_EDGE = 0.25  # longest side of a trusted triangle, as a share of the image's long side
MAX_DEPTH_RATIO = 1.5  # largest / smallest vertex depth of a trusted triangle
GRID = 4  # px between the pixel centres the map is interpolated at


def interpolated_depth(
    keypoints: np.ndarray,
    depths: np.ndarray,
    size: tuple[int, int],
    max_edge: float = MAX_EDGE,
    max_depth_ratio: float = MAX_DEPTH_RATIO,
    grid: int = GRID,
) -> np.ndarray:
    """``(H, W)`` float32 z-depth interpolated from the view's points (module docstring), ``0`` where invalid.

    Args:
        keypoints: ``(N, 2)`` observations in pixels (COLMAP's convention).
        depths: ``(N,)`` z-depth of each observation's 3D point in this view's camera (scene units).
        size: ``(W, H)`` of the image.
    """
    from scipy.spatial import Delaunay

    width, height = size
    keypoints, depths = np.asarray(keypoints, np.float64).reshape(-1, 2), np.asarray(depths, np.float64).ravel()
    inside = (
        np.isfinite(depths)
        & (depths > 0)
        & (keypoints[:, 0] >= 0)
        & (keypoints[:, 0] <= width)
        & (keypoints[:, 1] >= 0)
        & (keypoints[:, 1] <= height)
    )
    xy, inverse = keypoints[inside], 1 / depths[inside]
    xy, first = np.unique(xy, axis=0, return_index=True)  # one point observed twice at one pixel: once
    inverse = inverse[first]
    empty = np.zeros((height, width), np.float32)
    if len(xy) < 3:
        return empty
    if np.linalg.matrix_rank(xy - xy.mean(axis=0), tol=1e-9 * max(width, height)) < 2:  # every point on one line
        return empty
    try:
        triangulation = Delaunay(xy)
    except RuntimeError:  # Qhull's error (QhullError, a RuntimeError in every SciPy) on what is nearly a line
        return empty
    corners = xy[triangulation.simplices]  # (T, 3, 2)
    sides = np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2).max(axis=1)
    vertex_inverse = inverse[triangulation.simplices]  # (T, 3)
    trusted = (sides <= max_edge * max(width, height)) & (
        vertex_inverse.max(axis=1) <= max_depth_ratio * vertex_inverse.min(axis=1)
    )
    gw, gh = max(1, -(-width // grid)), max(1, -(-height // grid))
    gx = (np.arange(gw) + 0.5) * width / gw
    gy = (np.arange(gh) + 0.5) * height / gh
    points = np.stack(np.meshgrid(gx, gy), axis=-1).reshape(-1, 2)
    simplex = triangulation.find_simplex(points)
    valid = simplex >= 0
    valid[valid] = trusted[simplex[valid]]
    values = np.zeros(len(points))
    s = simplex[valid]
    transform = triangulation.transform[s]  # (M, 3, 2): the barycentric map of each point's triangle
    b = np.einsum("mij,mj->mi", transform[:, :2], points[valid] - transform[:, 2])
    weights = np.concatenate([b, 1 - b.sum(axis=1, keepdims=True)], axis=1)
    values[valid] = np.einsum("mi,mi->m", weights, vertex_inverse[s])
    inverse_map = values.reshape(gh, gw).astype(np.float32)
    mask = valid.reshape(gh, gw).astype(np.float32)
    # Normalised bilinear resizing: invalid samples (0) weigh nothing in the valid pixels beside them.
    weight = cv2.resize(mask, (width, height), interpolation=cv2.INTER_LINEAR)
    inverse_full = cv2.resize(inverse_map, (width, height), interpolation=cv2.INTER_LINEAR)
    ok = (cv2.resize(mask, (width, height), interpolation=cv2.INTER_NEAREST) > 0) & (weight > 0)
    depth = np.zeros((height, width), np.float32)
    depth[ok] = weight[ok] / inverse_full[ok]
    return depth
