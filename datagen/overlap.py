"""Ground-truth overlap of image pairs.

Definition (dense): ``overlap_i`` is the share of image i's valid-depth pixels whose surface point
is visible in image j, i.e. it (1) is in front of camera j, (2) projects inside image j, (3) agrees
with j's depth where it lands, ``|d_j - z| <= tol * z`` (a *relative* tolerance, because SfM depth
has an arbitrary scale), with ``d_j`` the depth of the pixel it falls in or the bilinear
interpolation of the four pixel centres around it (when all four are valid: this keeps surfaces
seen at grazing angles, whose depth changes a lot within one pixel), and (4) does not face away
from camera j (its normal, estimated from i's depth map, points towards j; this rejects the back of
thin walls, whose depth is within the tolerance of the front). ``box_i`` is the tight box of those
pixels of image i, computed from image i's own pixels; both directions are computed, never one
projected into the other.

Pixels are tested on a grid of stride ``s``: the grid cell ``[k s, (k + 1) s)`` (clipped to the
image) is represented by its middle pixel, and a kept sample contributes its whole cell to the box,
so at ``s = 1`` the box is exactly the tight box of the kept pixels. Boxes are xyxy in COLMAP's
pixel convention (``(0, 0)`` is the top-left corner of the top-left pixel).

Without dense depth, the same quantities come from the SfM points both views observe (``gt =
"sparse"``): ``overlap_i`` = shared points / points of i, ``box_i`` = tight box of i's observations
of the shared points.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from datagen.errors import BadInputError
from datagen.scene import View
from datagen.timing import StageTimer
from oetr.geometry import relative_pose, unproject

DEFAULT_GRID_SAMPLES = 200  # samples along the long side when the stride is automatic
# A point is rejected as back-facing when cos(normal, direction to camera j) is below this: only
# clearly back-facing points, since normals from a depth map are noisy.
BACK_FACING_COS = -0.05


def auto_stride(width: int, height: int, samples: int = DEFAULT_GRID_SAMPLES) -> int:
    """Grid stride giving about ``samples`` samples along the long side (at least 1)."""
    return max(1, round(max(width, height) / samples))


@dataclass(frozen=True)
class Overlap:
    """Overlap of a pair (image 0 = first view, image 1 = second).

    ``box0``/``box1`` are ``(4,)`` float64 xyxy pixel boxes, ``None`` when nothing is covisible.
    """

    overlap0: float
    overlap1: float
    box0: np.ndarray | None
    box1: np.ndarray | None
    gt: str

    @property
    def overlap(self) -> float:
        return min(self.overlap0, self.overlap1)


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


def sample_depth(depth: np.ndarray, K: np.ndarray, stride: int) -> DepthSamples:
    """Valid samples of a ``(H, W)`` z-depth map on a stride grid, unprojected with ``K``."""
    h, w = depth.shape
    x0, x1, xm = _grid_axis(w, stride)
    y0, y1, ym = _grid_axis(h, stride)
    d = depth[np.ix_(ym, xm)]
    rows, cols = np.nonzero(d > 0)
    rows, cols = ym[rows], xm[cols]
    points = _unproject_pixels(depth, K, rows, cols)
    normals = depth_normals(depth, K, rows, cols, points)
    cells = np.stack([x0[cols // stride], y0[rows // stride], x1[cols // stride], y1[rows // stride]], axis=1)
    return DepthSamples(points.astype(np.float32), normals.astype(np.float32), cells.astype(np.float64), stride)


def _unproject_pixels(depth: np.ndarray, K: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    xy = np.stack([cols + 0.5, rows + 0.5], axis=1)
    return unproject(xy, depth[rows, cols].astype(np.float64), K)


def depth_normals(depth: np.ndarray, K: np.ndarray, rows: np.ndarray, cols: np.ndarray, points: np.ndarray):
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
        gap_a = np.where(depth[ra, ca] > 0, np.abs(depth[ra, ca] - centre), np.inf)
        gap_b = np.where(depth[rb, cb] > 0, np.abs(depth[rb, cb] - centre), np.inf)
        forward = gap_a <= gap_b
        pa, pb = _unproject_pixels(depth, K, ra, ca), _unproject_pixels(depth, K, rb, cb)
        tangents.append(np.where(forward[:, None], pa - points, points - pb))
    normals = np.cross(tangents[0], tangents[1])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    away = np.sum(normals * points, axis=1) > 0  # the camera is at the origin
    normals[away] *= -1
    return normals


def visible_in(
    samples: DepthSamples, T_to_other: np.ndarray, K_other: np.ndarray, depth_other: np.ndarray, rel_tol: float
) -> np.ndarray:
    """``(N,)`` bool: which samples are visible in the other view (the four tests of the module doc).

    Args:
        T_to_other: ``(4, 4)`` transform from this view's camera frame to the other's.
        depth_other: ``(H', W')`` z-depth of the other view, 0 = invalid.
    """
    R = T_to_other[:3, :3].astype(np.float32)
    t = T_to_other[:3, 3].astype(np.float32)
    p = samples.points @ R.T + t
    idx = np.flatnonzero(p[:, 2] > 0)
    p = p[idx]
    zi = p[:, 2]
    xi = (K_other[0, 0] * p[:, 0] + K_other[0, 1] * p[:, 1]) / zi + K_other[0, 2]
    yi = K_other[1, 1] * p[:, 1] / zi + K_other[1, 2]
    h, w = depth_other.shape
    keep = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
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


def dense_overlap(
    view0: View,
    view1: View,
    samples0: DepthSamples,
    samples1: DepthSamples,
    depth0: np.ndarray,
    depth1: np.ndarray,
    rel_tol: float,
) -> Overlap:
    """Overlap of a pair from dense depth, in both directions (see the module docstring)."""
    T01 = relative_pose(view0.cam_from_world, view1.cam_from_world)
    keep0 = visible_in(samples0, T01, view1.K, depth1, rel_tol)
    keep1 = visible_in(samples1, np.linalg.inv(T01), view0.K, depth0, rel_tol)
    return Overlap(
        float(keep0.mean()) if samples0.count else 0.0,
        float(keep1.mean()) if samples1.count else 0.0,
        tight_box(samples0.cells, keep0),
        tight_box(samples1.cells, keep1),
        "dense",
    )


def sparse_overlap(view0: View, view1: View) -> Overlap:
    """Overlap of a pair from the SfM points both views observe (see the module docstring)."""
    ids0, first0 = np.unique(view0.point3D_ids, return_index=True)
    ids1, first1 = np.unique(view1.point3D_ids, return_index=True)
    shared = np.intersect1d(ids0, ids1)

    def side(ids, first, keypoints):
        if ids.size == 0 or shared.size == 0:
            return 0.0, None
        xy = keypoints[first[np.isin(ids, shared)]]
        return shared.size / ids.size, np.array([*xy.min(0), *xy.max(0)])

    overlap0, box0 = side(ids0, first0, view0.keypoints)
    overlap1, box1 = side(ids1, first1, view1.keypoints)
    return Overlap(overlap0, overlap1, box0, box1, "sparse")


class PairScorer:
    """Scores many pairs of one scene, reading each depth map once and caching its samples.

    Depth maps stay in an LRU cache bounded by ``cache_bytes`` (the samples of every view are
    small and all kept). A view whose depth file is bad raises its ``BadInputError`` for every
    pair it is in, without being re-read.

    Args:
        views: the scene's views.
        stride: grid stride in pixels, or ``None`` for :func:`auto_stride` per view.
        rel_tol: relative depth tolerance.
    """

    def __init__(
        self,
        views: list[View],
        stride: int | None = None,
        rel_tol: float = 0.02,
        cache_bytes: int = 1 << 30,
        timer: StageTimer | None = None,
    ):
        self.views = views
        self.stride = stride
        self.rel_tol = rel_tol
        self.cache_bytes = cache_bytes
        self.timer = timer or StageTimer()
        self._depths: OrderedDict[int, np.ndarray] = OrderedDict()
        self._samples: dict[int, DepthSamples] = {}
        self._bad: dict[int, BadInputError] = {}

    @property
    def bad_views(self) -> dict[int, BadInputError]:
        """Views whose depth could not be read, with the error."""
        return dict(self._bad)

    def stride_of(self, i: int) -> int:
        view = self.views[i]
        return self.stride or auto_stride(view.width, view.height)

    def depth(self, i: int) -> np.ndarray:
        if i in self._bad:
            raise self._bad[i]
        if i in self._depths:
            self._depths.move_to_end(i)
            return self._depths[i]
        try:
            with self.timer("read_depth"):
                depth = self.views[i].load_depth()
        except BadInputError as e:
            self._bad[i] = e
            raise
        self._depths[i] = depth
        while sum(d.nbytes for d in self._depths.values()) > self.cache_bytes and len(self._depths) > 2:
            self._depths.popitem(last=False)
        return depth

    def samples(self, i: int) -> DepthSamples:
        if i not in self._samples:
            depth = self.depth(i)
            with self.timer("score"):
                self._samples[i] = sample_depth(depth, self.views[i].K, self.stride_of(i))
        return self._samples[i]

    def score(self, i: int, j: int) -> Overlap:
        """Dense overlap of views ``i`` (image 0) and ``j`` (image 1); raises ``BadInputError``."""
        samples_i, samples_j = self.samples(i), self.samples(j)
        depth_i, depth_j = self.depth(i), self.depth(j)
        with self.timer("score"):
            return dense_overlap(self.views[i], self.views[j], samples_i, samples_j, depth_i, depth_j, self.rel_tol)
