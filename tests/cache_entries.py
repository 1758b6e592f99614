"""Real entries of both caches of ``oetr evaluate`` for their tests: a zoomed texture pair matched by the code in
the ``none``, ``gt`` and (checked) ``model`` modes, pose estimates made from exact correspondences, each written
by its cache's own ``store``, with what reading it back must give."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matching_pairs import zoom_pair

from oetr.eval.cache import CachedMatches, MatchCache, Sizes, entry_identity, matcher_settings
from oetr.eval.metrics import counted, normalized_points
from oetr.eval.pose_cache import CountedEstimate, PoseCache, pose_identity
from oetr.eval.settings import EvaluationSettings
from oetr.geometry.cameras import Camera, PairGeometry, Pose
from oetr.geometry.estimators import make_estimator
from oetr.geometry.pinhole import project, transform
from oetr.guidance.check import GuidanceCheck
from oetr.guidance.guide import guide_pair
from oetr.guidance.modes import GT, MODEL, NONE
from oetr.matchers import make_matcher

PAIR = "a-b"
# The zoomed pair's truth: image 1 is image 0's pixels [40, 120) x [53, 113) at twice their resolution.
BOXES = (np.array([40.0, 53, 120, 113]), np.array([0.0, 0, 160, 120]))
SETTINGS = EvaluationSettings(long_side=128, check=GuidanceCheck(plain_enough=0))  # model: always both results


@dataclass
class MatchEntry:
    """A written match entry: its cache's folder, its file, identity, the pair's image sizes and the entry given
    to ``store``."""

    folder: Path
    path: Path
    identity: dict
    sizes: Sizes
    entry: CachedMatches

    def cache(self) -> MatchCache:
        return MatchCache(self.folder)

    def load(self, cache: MatchCache) -> CachedMatches | None:
        return cache.load(self.identity, self.sizes)

    def same(self, value: CachedMatches) -> bool:
        return same_matches(value, self.entry)


@dataclass
class PoseEntry:
    """A written pose entry: its cache's folder, its file, identity, the number of matches and the estimates
    given to ``store``."""

    folder: Path
    path: Path
    identity: dict
    num_matches: int
    estimates: dict[tuple[str, int], CountedEstimate]

    def cache(self) -> PoseCache:
        return PoseCache(self.folder)

    def load(self, cache: PoseCache) -> dict[tuple[str, int], CountedEstimate] | None:
        return cache.load(self.identity, self.num_matches)

    def same(self, value: dict[tuple[str, int], CountedEstimate]) -> bool:
        return same_estimates(value, self.estimates)


def write_match_entries(folder: Path) -> dict[str, MatchEntry]:
    """``{mode: entry}`` of the zoomed pair matched with SIFT in the ``none``, ``gt`` and ``model`` modes."""
    image0, image1, _ = zoom_pair(320, (160, 120), factor=2)
    sizes = ((image0.shape[1], image0.shape[0]), (image1.shape[1], image1.shape[0]))
    matcher, cache = make_matcher("sift", max_keypoints=128), MatchCache(folder)
    overlap = {NONE: None, GT: [b.tolist() for b in BOXES], MODEL: "model digest"}
    written = {}
    for mode in (NONE, GT, MODEL):
        matched, boxes = guide_pair(matcher, image0, image1, mode, lambda: BOXES, SETTINGS)
        entry = CachedMatches(*boxes, matched, 0.25)
        identity = entry_identity(
            PAIR, "images", mode, matcher_settings(matcher), SETTINGS.matching(mode), overlap[mode]
        )
        cache.store(identity, entry)
        written[mode] = MatchEntry(folder, cache.path(identity), identity, sizes, entry)
    return written


class _Nothing:
    """An estimator that never finds a pose (so that an entry holds both kinds of estimate)."""

    def __call__(self, x0, x1, threshold):
        return None

    def __repr__(self) -> str:
        return "_Nothing()"


def write_pose_entry(folder: Path) -> PoseEntry:
    """Estimates of OpenCV's RANSAC, PoseLib and an estimator that finds nothing at three thresholds, from 60
    exact correspondences of random points in front of two cameras."""
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    geometry = PairGeometry(Camera(K, 640, 480), Camera(K, 640, 480), Pose.from_rt(np.eye(3), np.array([1, 0.1, 0])))
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(-2, 2, 60), rng.uniform(-1.5, 1.5, 60), rng.uniform(4, 8, 60)])
    mkpts0, _ = project(points, K)
    mkpts1, _ = project(transform(geometry.T_0to1.matrix, points), K)
    estimators = {"ransac": make_estimator("ransac"), "poselib": make_estimator("poselib"), "nothing": _Nothing()}
    thresholds = (0.5 / 500, 1 / 500, 2 / 500)
    x0, x1 = normalized_points(mkpts0, mkpts1, geometry)
    estimates = {
        (name, j): counted(estimator(x0, x1, t))
        for name, estimator in estimators.items()
        for j, t in enumerate(thresholds)
    }
    cache = PoseCache(folder)
    identity = pose_identity(PAIR, mkpts0, mkpts1, geometry, estimators, thresholds)
    cache.store(identity, estimates)
    (path,) = folder.glob("*.npz")
    return PoseEntry(folder, path, identity, len(points), estimates)


def same_matches(a: CachedMatches, b: CachedMatches) -> bool:
    """Whether two match entries hold the same values (arrays equal with their dtypes)."""
    ma, mb = a.matched.matches, b.matched.matches
    arrays = [(ma.kpts0, mb.kpts0), (ma.kpts1, mb.kpts1), (ma.matches, mb.matches), (ma.scores, mb.scores)]
    boxes = all(
        (x is None and y is None) or (x is not None and y is not None and _same(np.asarray(x, np.float64), y))
        for x, y in ((a.box0, b.box0), (a.box1, b.box1))
    )
    fields = [(m.path, m.windows, m.reason, m.verified) for m in (a.matched, b.matched)]
    return all(_same(x, y) for x, y in arrays) and boxes and fields[0] == fields[1] and a.seconds == b.seconds


def same_estimates(a: dict, b: dict) -> bool:
    """Whether two ``{(estimator, threshold index): estimate}`` hold the same estimates."""
    if a.keys() != b.keys():
        return False
    for key, x in a.items():
        y = b[key]
        if (x is None) != (y is None):
            return False
        if x is not None and not (_same(x[0], y[0]) and _same(x[1], y[1]) and x[2] == y[2]):
            return False
    return True


def _same(x: np.ndarray, y: np.ndarray) -> bool:
    return x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y)
