"""The per-pair decision that makes guidance safe to leave on: keep the guided result only where it is
verified better than plain matching.

Guided matching (:mod:`oetr.guidance.matching`) rescues pairs that plain matching loses (a small region of one
image seen large in the other) and breaks pairs that plain matching solves (a box that cuts the
overlap, a crop that loses the texture matching relied on). Which of the two happened can be seen
after matching, without ground truth, in the number of *geometrically verified* matches
(:func:`oetr.geometry.two_view.verified_inliers`: the RANSAC inliers of a fundamental matrix, or of a
homography for a planar scene). So :func:`checked_match` decides per pair, plain matching first:

1. Match the whole images (plain). With at least :attr:`GuidanceCheck.plain_enough` verified
   inliers plain matching already works: keep it (``kept-plain-enough``), and neither the boxes
   nor the guided match are computed. This is what holds the cost down on easy pairs.
2. Otherwise estimate the boxes. Degenerate boxes keep plain (``fallback-degenerate-box``), and so do
   boxes whose crops would change what the matcher sees by less than :attr:`GuidanceCheck.min_change`
   (``fallback-boxes-cover-images``: matching them would repeat plain matching).
3. Match the crops (guided) and keep them only where their verified inliers cover more than
   :attr:`GuidanceCheck.min_gain` times the grid cells plain's cover (``guided``); else keep plain
   (``fallback-plain-verified-better``). Coverage, not count: crops enlarged to the matching
   resolution find more inliers in less of the scene, and a box that cuts the overlap in half can
   verify as many inliers as the whole images, in half the cells. The crops are matched on what plain
   matching found where they keep its resolution (:mod:`oetr.guidance.plain_reuse`: the image whose overlap is
   the larger one is not detected again), so that the check costs little more than the guided pass alone.

Both results are verified in the same units, pixels at the plain matching resolution, so the counts
compare the same thing. :attr:`oetr.guidance.matching.PairMatches.reason` says in words why a path was taken,
with the counts; :attr:`~oetr.guidance.matching.PairMatches.verified` holds them. The thresholds were chosen on
the 13 real development sets with poses (``bench/real_sets.py --plain-enough 0``, then ``bench/gate_sweep.py``;
figures in the model card) by one rule: the largest mean pose AUC@10 over the sets, with OpenCV's RANSAC and with
PoseLib, among the gates that leave no set more than 0.5 below plain matching with either. For the shipped model
that is ``min_gain`` 1.3 (``plain_enough`` 50, 100 or 200 move that mean by under 0.1; 100 is kept): with
``min_gain`` 1 the crops lost 1.1 (RANSAC) on the drone set, where they won 0.9 on the mean.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from oetr.geometry.two_view import verified_inliers
from oetr.guidance.matching import (
    FALLBACK_DEGENERATE,
    GUIDED,
    PairMatches,
    Window,
    WindowMatcher,
    image_size,
    match_windows,
    plan_windows,
    whole_windows,
)
from oetr.guidance.plain_reuse import match_on_plain
from oetr.matchers import Matcher, Matches
from oetr.utils.settings_flags import GUIDANCE, setting

KEPT_PLAIN_ENOUGH = "kept-plain-enough"
FALLBACK_COVER = "fallback-boxes-cover-images"
FALLBACK_PLAIN_BETTER = "fallback-plain-verified-better"
CHECKED_PATHS = (GUIDED, KEPT_PLAIN_ENOUGH, FALLBACK_DEGENERATE, FALLBACK_COVER, FALLBACK_PLAIN_BETTER)

Boxes = tuple[np.ndarray | None, np.ndarray | None]


@dataclass(frozen=True)
class Verified:
    """What verification found in one result: ``inliers`` (verified matches) and ``cells`` (cells of a
    ``grid x grid`` division of each image holding one of them, summed over both images)."""

    inliers: int
    cells: int


def _covered_cells(points: np.ndarray, size: tuple[int, int], grid: int) -> int:
    """Cells of a ``grid x grid`` division of a ``size`` ``(W, H)`` image holding one of ``(K, 2)`` points."""
    cols = np.clip((points[:, 0] * grid / size[0]).astype(int), 0, grid - 1)
    rows = np.clip((points[:, 1] * grid / size[1]).astype(int), 0, grid - 1)
    return len(np.unique(rows * grid + cols))


@dataclass(frozen=True)
class GuidanceCheck:
    """The thresholds of :func:`checked_match` (see the module docstring).

    Attributes:
        plain_enough: verified plain inliers from which plain matching is kept without trying guidance
            (0: never, always compare both).
        min_gain: guided matching is kept where its verified inliers cover more than this many times the grid
            cells plain's cover.
        min_change: crops are matched only when they change the matcher's view of an image by more than
            this: a share of the image cut away, or a relative change of its resize ratio.
        threshold: RANSAC inlier threshold of the verification, pixels at the plain matching resolution.
        grid: the verified inliers' coverage is counted in cells of a ``grid x grid`` division of each image.
        reuse_plain: the crops are matched by :func:`oetr.guidance.plain_reuse.match_on_plain` (an image whose
            crop keeps plain's resolution on plain's keypoints); ``False``: every crop detected again.
    """

    plain_enough: int = setting(
        100,
        "--guidance checked: plain results with this many verified inliers are kept without trying the boxes "
        "(default 100; 0: always compare both)",
        GUIDANCE,
        type=int,
        metavar="N",
    )
    min_gain: float = 1.3
    min_change: float = 0.1
    threshold: float = 2.0
    grid: int = 16
    reuse_plain: bool = True

    def __post_init__(self):
        if self.plain_enough < 0 or self.min_gain < 0 or not 0 <= self.min_change < 1 or self.threshold <= 0:
            raise ValueError(f"invalid guidance check {self}")

    def verify(self, matches: Matches, plain: tuple[Window, Window]) -> Verified:
        """The verified matches of ``matches`` (original pixels), judged at the resolution of the
        ``plain`` windows: how many, and the grid cells of both images they cover."""
        points0, points1 = plain[0].from_image(matches.mkpts0), plain[1].from_image(matches.mkpts1)
        keep = verified_inliers(points0, points1, self.threshold)
        if keep is None:
            return Verified(0, 0)
        cells = sum(
            _covered_cells(points[keep], (w.out_width, w.out_height), self.grid)
            for points, w in ((points0, plain[0]), (points1, plain[1]))
        )
        return Verified(int(keep.sum()), cells)

    def changes(self, guided: tuple[Window, Window], plain: tuple[Window, Window]) -> bool:
        """Whether the ``guided`` windows show either image differently enough from ``plain`` to match."""
        for g, p in zip(guided, plain, strict=True):
            cut = 1 - (g.width * g.height) / (p.width * p.height)
            zoom = float(np.mean(g.scale / p.scale))
            if cut > self.min_change or abs(zoom - 1) > self.min_change:
                return True
        return False


def checked_match(
    matcher: Matcher | WindowMatcher,
    image0: np.ndarray,
    image1: np.ndarray,
    estimate_boxes: Callable[[], Boxes],
    check: GuidanceCheck,
    *,
    long_side: int | None = None,
    min_box_side: float = 8.0,
    box_margin: float = 0.0,
    plain: Matches | None = None,
) -> tuple[PairMatches, Boxes]:
    """Match two RGB uint8 images ``(H, W, 3)`` plain or guided, whichever :class:`GuidanceCheck`
    verifies better (the module docstring's steps).

    Args:
        estimate_boxes: returns the ``(4,)`` xyxy overlap boxes (image pixels); called only when plain
            matching is not enough (step 2). What it raises propagates.
        long_side, min_box_side, box_margin: as for :func:`oetr.guidance.matching.match_pair`.
        plain: the plain result of these images at ``long_side``, when the caller has it already
            (``oetr evaluate`` with the ``none`` mode): it is not matched again.
    Returns:
        The chosen result (its ``path``, ``reason`` and ``verified`` say which and why) and the boxes
        (``None, None`` when they were not needed).
    """
    plain_windows = whole_windows(image0, image1, long_side)
    if plain is None:
        plain = match_windows(matcher, image0, image1, plain_windows)
    verified = {"plain": check.verify(plain, plain_windows)}

    def result(path: str, reason: str, matches: Matches = plain, windows=plain_windows) -> PairMatches:
        return PairMatches(matches, path, windows, reason, {k: asdict(v) for k, v in verified.items()})

    n_plain = verified["plain"].inliers
    if check.plain_enough and n_plain >= check.plain_enough:
        reason = f"plain matching has {n_plain} verified inliers (>= {check.plain_enough})"
        return result(KEPT_PLAIN_ENOUGH, reason), (None, None)
    boxes = estimate_boxes()
    guided_windows = plan_windows(image_size(image0), image_size(image1), *boxes, long_side, min_box_side, box_margin)
    if guided_windows is None:
        return result(FALLBACK_DEGENERATE, "missing or degenerate box"), boxes
    if not check.changes(guided_windows, plain_windows):
        reason = f"the boxes cover the images (crops would change them by at most {check.min_change:g})"
        return result(FALLBACK_COVER, reason), boxes
    if check.reuse_plain:
        guided = match_on_plain(matcher, image0, image1, guided_windows, plain, plain_windows)
    else:
        guided = match_windows(matcher, image0, image1, guided_windows)
    verified["guided"] = check.verify(guided, plain_windows)
    g, p = verified["guided"], verified["plain"]
    counts = f"guided {g.inliers} vs plain {p.inliers} verified inliers in {g.cells} vs {p.cells} grid cells"
    if g.cells > check.min_gain * p.cells:
        return result(GUIDED, counts, guided, guided_windows), boxes
    return result(FALLBACK_PLAIN_BETTER, counts), boxes
