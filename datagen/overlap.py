"""Ground-truth overlap of image pairs.

Definition (dense): ``overlap_i`` is the share of image i's valid-depth pixels whose surface point
is visible in image j: in front of camera j, inside image j, depth-consistent with j's depth within
a *relative* tolerance, and not facing away from j (the exact test, its grid and its pixel
convention are in :mod:`oetr.visibility`). ``box_i`` is the tight box of those pixels of image i,
computed from image i's own pixels; both directions are computed, never one projected into the
other. A pair's overlap is ``min(overlap0, overlap1)``.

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
from oetr.geometry import relative_pose
from oetr.visibility import DepthSamples, sample_depth, tight_box, visible_in

DEFAULT_GRID_SAMPLES = 200  # samples along the long side when the stride is automatic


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


def dense_overlap(
    view0: View,
    view1: View,
    samples0: DepthSamples,
    samples1: DepthSamples,
    depth0: np.ndarray,
    depth1: np.ndarray,
    rel_tol: float,
    region0=None,
    region1=None,
) -> Overlap:
    """Overlap of a pair from dense depth, in both directions (see the module docstring).

    ``region0``/``region1`` (xyxy, depth pixels) restrict each view to a crop; the samples must
    then have been made with the same region.
    """
    T01 = relative_pose(view0.cam_from_world, view1.cam_from_world)
    keep0 = visible_in(samples0, T01, view1.K, depth1, rel_tol, region1)
    keep1 = visible_in(samples1, np.linalg.inv(T01), view0.K, depth0, rel_tol, region0)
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
