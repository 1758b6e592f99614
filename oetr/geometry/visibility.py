"""Which pixels of one depth map are visible in another view: the ground-truth overlap test.

For a sample of view i (a valid-depth pixel, unprojected), visible in view j means: (1) in front of
camera j, (2) inside image j (or inside a given region of it, e.g. a crop), (3) depth-consistent:
``|d_j - z| <= tol * z`` (*relative* tolerance: SfM depth has an arbitrary scale) with ``d_j`` the
depth of the pixel it falls in or the bilinear interpolation of the four pixel centres around it
(when all four are valid: this keeps surfaces seen at grazing angles, whose depth changes a lot
within one pixel), and (4) not facing away from camera j (normal estimated from i's depth map;
this rejects the back of thin walls, whose depth is within the tolerance of the front).

Samples lie on a grid of stride ``s``: the cell ``[k s, (k + 1) s)`` (clipped to the map) is
represented by its middle pixel, and a kept sample contributes its whole cell to the box, so at
``s = 1`` the box is exactly the tight box of the kept pixels. Pixels and boxes follow COLMAP:
``(0, 0)`` is the top-left corner of the top-left pixel; boxes are xyxy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oetr.geometry.cameras import Camera, PairGeometry, Pose

# A point is rejected as back-facing when cos(normal, direction to camera j) is below this: only
# clearly back-facing points, since normals from a depth map are noisy.
BACK_FACING_COS = -0.05


@dataclass(frozen=True)
class DepthSamples:
    """The valid-depth samples of one view on a stride grid.

    Attributes:
        points: ``(N, 3)`` float32 camera-frame points of the valid samples.
        normals: ``(N, 3)`` float32 camera-frame unit surface normals, facing the camera.
        cells: ``(N, 4)`` float64 xyxy pixel cell each sample stands for.
        stride: grid stride in pixels.
    """

    points: np.ndarray
    normals: np.ndarray
    cells: np.ndarray
    stride: int

    @property
    def count(self) -> int:
        return len(self.points)


def _grid_axis(length: int, stride: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cell starts, ends (exclusive) and middle pixel index along one axis."""
    starts = np.arange(0, length, stride)
    ends = np.minimum(starts + stride, length)
    return starts, ends, (starts + ends - 1) // 2


def sample_depth(depth: np.ndarray, camera: Camera, stride: int, region=None) -> DepthSamples:
    """Valid samples of a ``(H, W)`` z-depth map on a stride grid, unprojected by the map's ``camera``.

    ``region`` (xyxy, depth-map pixels) keeps only the samples whose pixel centre lies inside it
    and clips their cells to it: the samples of a crop of the image, without cropping the map.
    """
    h, w = depth.shape
    x0, x1, xm = _grid_axis(w, stride)
    y0, y1, ym = _grid_axis(h, stride)
    d = depth[np.ix_(ym, xm)]
    rows, cols = np.nonzero(d > 0)
    rows, cols = ym[rows], xm[cols]
    cells = np.stack([x0[cols // stride], y0[rows // stride], x1[cols // stride], y1[rows // stride]], axis=1)
    cells = cells.astype(np.float64)
    if region is not None:
        rx0, ry0, rx1, ry1 = region
        keep = (cols + 0.5 >= rx0) & (cols + 0.5 < rx1) & (rows + 0.5 >= ry0) & (rows + 0.5 < ry1)
        rows, cols = rows[keep], cols[keep]
        cells = np.clip(cells[keep], [rx0, ry0, rx0, ry0], [rx1, ry1, rx1, ry1])
    points = _unproject_pixels(depth, camera, rows, cols)
    normals = depth_normals(depth, camera, rows, cols, points)
    return DepthSamples(points.astype(np.float32), normals.astype(np.float32), cells, stride)


def _unproject_pixels(depth: np.ndarray, camera: Camera, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    xy = np.stack([cols + 0.5, rows + 0.5], axis=1)
    return camera.unproject(xy, depth[rows, cols].astype(np.float64))


def depth_normals(depth: np.ndarray, camera: Camera, rows: np.ndarray, cols: np.ndarray, points: np.ndarray):
    """``(N, 3)`` unit normals at pixels ``(rows, cols)`` of a depth map, oriented towards the camera.

    Tangents are differences to the horizontal and vertical neighbour whose depth is closer to the
    centre's (one-sided across depth edges); an invalid neighbour counts as infinitely far.
    """
    h, w = depth.shape
    centre = depth[rows, cols]
    tangents = []
    for dr, dc in ((0, 1), (1, 0)):
        ra, ca = np.minimum(rows + dr, h - 1), np.minimum(cols + dc, w - 1)
        rb, cb = np.maximum(rows - dr, 0), np.maximum(cols - dc, 0)
        da, db = depth[ra, ca], depth[rb, cb]
        gap_a = np.where(da > 0, np.abs(da - centre), np.inf)
        gap_b = np.where(db > 0, np.abs(db - centre), np.inf)
        forward = gap_a <= gap_b
        # Unproject only the chosen neighbour; (p_b - p) * -1 == p - p_b exactly.
        neighbour = _unproject_pixels(depth, camera, np.where(forward, ra, rb), np.where(forward, ca, cb))
        tangents.append((neighbour - points) * np.where(forward, 1.0, -1.0)[:, None])
    normals = np.cross(tangents[0], tangents[1])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    away = np.sum(normals * points, axis=1) > 0  # the camera is at the origin
    normals[away] *= -1
    return normals


def visible_in(
    samples: DepthSamples,
    T_to_other: Pose,
    camera_other: Camera,
    depth_other: np.ndarray,
    rel_tol: float,
    bounds=None,
) -> np.ndarray:
    """``(N,)`` bool: which samples are visible in the other view (the four tests of the module doc).

    Args:
        T_to_other: the transform from this view's camera frame to the other's.
        camera_other: the camera of the other view's depth map.
        depth_other: ``(H', W')`` z-depth of the other view, 0 = invalid.
        bounds: xyxy region of the other view a point must land in (default: the whole map), e.g.
            a crop of it.
    """
    R = T_to_other.R.astype(np.float32)
    t = T_to_other.t.astype(np.float32)
    K_other = camera_other.K
    p = samples.points @ R.T + t
    idx = np.flatnonzero(p[:, 2] > 0)
    p = p[idx]
    zi = p[:, 2]
    xi = (K_other[0, 0] * p[:, 0] + K_other[0, 1] * p[:, 1]) / zi + K_other[0, 2]
    yi = K_other[1, 1] * p[:, 1] / zi + K_other[1, 2]
    h, w = depth_other.shape
    bx0, by0, bx1, by1 = bounds if bounds is not None else (0, 0, w, h)
    keep = (xi >= bx0) & (xi < bx1) & (yi >= by0) & (yi < by1)
    idx, p, xi, yi, zi = idx[keep], p[keep], xi[keep], yi[keep], zi[keep]
    facing = -np.einsum("nc,nc->n", samples.normals[idx] @ R.T, p) >= BACK_FACING_COS * np.sqrt(
        np.einsum("nc,nc->n", p, p)
    )
    idx, xi, yi, zi = idx[facing], xi[facing], yi[facing], zi[facing]
    nearest = depth_other[yi.astype(np.int64), xi.astype(np.int64)]
    consistent = (nearest > 0) & (np.abs(nearest - zi) <= rel_tol * zi)
    # Bilinear depth from the four pixel centres around the point, where all four are valid.
    x0 = np.clip(np.floor(xi - 0.5).astype(np.int64), 0, w - 1)
    y0 = np.clip(np.floor(yi - 0.5).astype(np.int64), 0, h - 1)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = np.clip(xi - 0.5 - x0, 0, 1), np.clip(yi - 0.5 - y0, 0, 1)
    d00, d01, d10, d11 = depth_other[y0, x0], depth_other[y0, x1], depth_other[y1, x0], depth_other[y1, x1]
    bilinear = (d00 * (1 - fx) + d01 * fx) * (1 - fy) + (d10 * (1 - fx) + d11 * fx) * fy
    all_valid = (d00 > 0) & (d01 > 0) & (d10 > 0) & (d11 > 0)
    consistent |= all_valid & (np.abs(bilinear - zi) <= rel_tol * zi)
    visible = np.zeros(samples.count, bool)
    visible[idx] = consistent
    return visible


def tight_box(cells: np.ndarray, keep: np.ndarray) -> np.ndarray | None:
    """``(4,)`` xyxy union box of the kept cells, ``None`` when none is kept."""
    if not keep.any():
        return None
    kept = cells[keep]
    return np.array([kept[:, 0].min(), kept[:, 1].min(), kept[:, 2].max(), kept[:, 3].max()])


def samples_overlap(
    samples0: DepthSamples,
    samples1: DepthSamples,
    depth0: np.ndarray,
    depth1: np.ndarray,
    geometry: PairGeometry,
    rel_tol: float,
    region0=None,
    region1=None,
) -> tuple[float, float, np.ndarray | None, np.ndarray | None]:
    """Overlap of two views in both directions, from samples made beforehand: the one implementation of
    the ground truth (:func:`depth_overlap` samples and calls it; ``datagen`` calls it with cached samples).

    Args:
        samples0, samples1: :func:`sample_depth` of ``depth0`` and ``depth1`` (with ``region0`` / ``region1``).
        depth0, depth1: ``(H_k, W_k)`` z-depth, 0 = invalid.
        geometry: the cameras of the two depth maps and the camera-0 -> camera-1 transform.
        rel_tol: relative depth tolerance.
        region0, region1: xyxy regions (depth pixels) the views are restricted to (crops), or ``None``.
    Returns:
        ``(overlap0, overlap1, box0, box1)``: shares of each view's valid samples visible in the
        other (0 for a view without samples), and ``(4,)`` float64 xyxy boxes in depth pixels
        (``None`` when nothing is visible).
    """
    keep0 = visible_in(samples0, geometry.T_0to1, geometry.camera1, depth1, rel_tol, region1)
    keep1 = visible_in(samples1, geometry.T_0to1.inv(), geometry.camera0, depth0, rel_tol, region0)
    return (
        float(keep0.mean()) if samples0.count else 0.0,
        float(keep1.mean()) if samples1.count else 0.0,
        tight_box(samples0.cells, keep0),
        tight_box(samples1.cells, keep1),
    )


def depth_overlap(
    depth0: np.ndarray,
    depth1: np.ndarray,
    geometry: PairGeometry,
    rel_tol: float,
    stride: int = 1,
    region0=None,
    region1=None,
):
    """Overlap of two views from their z-depth maps, in both directions: :func:`samples_overlap` on
    the views' samples at ``stride`` (arguments and result as there)."""
    samples0 = sample_depth(depth0, geometry.camera0, stride, region0)
    samples1 = sample_depth(depth1, geometry.camera1, stride, region1)
    return samples_overlap(samples0, samples1, depth0, depth1, geometry, rel_tol, region0, region1)
