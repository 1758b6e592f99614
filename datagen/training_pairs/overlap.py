"""Ground-truth overlap of image pairs.

Definition (dense): ``overlap_i`` is the share of image i's valid-depth pixels whose surface point
is visible in image j: in front of camera j, inside image j, depth-consistent with j's depth within
a *relative* tolerance, and not facing away from j (the exact test, its grid and its pixel
convention are in :mod:`oetr.geometry.visibility`). ``box_i`` is the tight box of those pixels of image i,
computed from image i's own pixels; both directions are computed, never one projected into the
other. A pair's overlap is ``min(overlap0, overlap1)``.

With depth interpolated from each view's SfM points (:mod:`datagen.point_depth`), the same dense definition
applies to those maps (``gt = "points"``). Without any depth, the same quantities come from the SfM points both
views observe (``gt = "sparse"``): ``overlap_i`` = shared points / points of i, ``box_i`` = tight box of i's
observations of the shared points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datagen.cache import ByteLRU
from datagen.errors import BadInputError
from datagen.point_depth import POINTS
from datagen.scene import View
from datagen.timing import StageTimer
from oetr.geometry.cameras import PairGeometry
from oetr.geometry.visibility import DepthSamples, sample_depth, samples_overlap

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
    gt: str = "dense",
) -> Overlap:
    """Overlap of a pair from dense depth, in both directions (see the module docstring): the views'
    :func:`oetr.geometry.visibility.samples_overlap`, with their intrinsics and relative pose.

    ``region0``/``region1`` (xyxy, depth pixels) restrict each view to a crop; the samples must
    then have been made with the same region. ``gt`` labels the result (``"points"``: interpolated depth).
    """
    geometry = PairGeometry.from_views(view0.camera, view0.cam_from_world, view1.camera, view1.cam_from_world)
    result = samples_overlap(samples0, samples1, depth0, depth1, geometry, rel_tol, region0, region1)
    return Overlap(*result, gt)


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
        cache_bytes: budget of the depth cache (:class:`datagen.cache.ByteLRU`; the two maps of the
            pair being scored stay whatever their size).
        timer: where the seconds of reading and scoring are added (a new one by default).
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
        self.timer = timer or StageTimer()
        self._depths: ByteLRU[np.ndarray] = ByteLRU(cache_bytes, size_of=lambda depth: depth.nbytes)
        self._samples: dict[int, DepthSamples] = {}
        self._bad: dict[int, BadInputError] = {}

    @property
    def bad_views(self) -> dict[int, BadInputError]:
        """Views whose depth could not be read, with the error."""
        return dict(self._bad)

    def stride_of(self, i: int) -> int:
        view = self.views[i]
        return self.stride or auto_stride(*view.camera.size)

    def depth(self, i: int) -> np.ndarray:
        """``(H, W)`` depth map of view ``i``, read at most once while it stays in the cache."""
        if i in self._bad:
            raise self._bad[i]
        return self._depths.get_or_compute(i, lambda: self._read_depth(i))

    def _read_depth(self, i: int) -> np.ndarray:
        try:
            with self.timer("read_depth"):
                return self.views[i].load_depth()
        except BadInputError as e:
            self._bad[i] = e
            raise

    def samples(self, i: int) -> DepthSamples:
        if i not in self._samples:
            depth = self.depth(i)
            with self.timer("score"):
                self._samples[i] = sample_depth(depth, self.views[i].camera, self.stride_of(i))
        return self._samples[i]

    def score(self, i: int, j: int) -> Overlap:
        """Dense overlap of views ``i`` (image 0) and ``j`` (image 1); raises ``BadInputError``."""
        samples_i, samples_j = self.samples(i), self.samples(j)
        depth_i, depth_j = self.depth(i), self.depth(j)
        with self.timer("score"):
            return dense_overlap(
                self.views[i], self.views[j], samples_i, samples_j, depth_i, depth_j, self.rel_tol, gt=self.gt(i, j)
            )

    def gt(self, i: int, j: int) -> str:
        """The ground-truth kind of views ``i`` and ``j``'s dense overlap: ``"points"`` when either view's depth is
        interpolated from SfM points, ``"dense"`` otherwise."""
        return POINTS if POINTS in (self.views[i].depth_format, self.views[j].depth_format) else "dense"
