"""One keypoint set per image from matches found pair by pair (guided matching crops differently per pair).

hloc's layout (:mod:`oetr.hloc.io`) gives every image *one* keypoint set and every pair indices into
those sets. Guided matching (:func:`oetr.guidance.matching.match_pair`) detects keypoints in each pair's own
crops, so the same image point is found again, a little elsewhere, in every pair it takes part in.
:class:`FeaturePool` turns the pairs' matches into hloc's form:

* **What is kept.** Only keypoints that take part in a match: an image's pool is the union of its
  *matched* keypoints over all its pairs. A keypoint that matches nothing in its own pair would
  have to be matched again against other images' *pooled* keypoints to be of use, which is not
  what guided matching does; kept, it would only multiply each image's keypoints (every pair's
  crops detect thousands) and the size of a COLMAP database. So every pooled keypoint belongs to at
  least one match (hloc's ``extract_features`` stores all detections; its ``match_dense``
  aggregation, which has the same problem as this module, stores matched ones).
* **Merging.** A keypoint within ``radius`` pixels (original image pixels, ``distance <= radius``)
  of a pooled keypoint of its image is that keypoint: its match points at it. Otherwise it is a
  new pooled keypoint, which later keypoints within ``radius`` of it join. Keypoints within
  ``radius`` of several pooled keypoints join the nearest (the lowest index on a tie).
* **Which one is kept: the first.** A pooled keypoint keeps the position, descriptor, detection
  score and pixel size of the first keypoint found there (pairs in the order given, then each
  pair's matches in the matcher's order). Positions never move, so earlier merge decisions and the
  geometry of matches already pooled stay valid, and the descriptor is the one measured at the
  stored position. The alternative, the highest detection score, compares scores of crops matched at
  different resolutions, which no detector makes comparable.
* **One-to-one.** Two matches of one pair whose keypoints join the same pooled keypoint of one image
  (duplicates found at one spot, e.g. SIFT's several orientations, or two keypoints of a crop closer
  than ``radius``) would give that keypoint two matches; ``matches0`` has room for one. Per pair,
  matches are kept by decreasing score (the first on a tie) while neither of their pooled keypoints
  is taken; the others are dropped (and counted), and a new keypoint that only they used is not
  pooled, so that every pooled keypoint still takes part in a match.

The result is deterministic for a given order of pairs (no hashing of floats, no sets in the order).
Pixels are COLMAP's (``(0, 0)`` the top-left corner of the image), as everywhere in this package.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from oetr.hloc.io import ImageFeatures
from oetr.matchers import Matches

MERGE_RADIUS = 1.0  # px in the original image (the default of `oetr match --merge-radius`)


class _Grid:
    """Points in square cells of ``cell`` pixels: the points within ``radius <= cell`` of a query
    lie in its cell or the eight around it."""

    def __init__(self, cell: float):
        self.cell = cell
        self.cells: dict[tuple[int, int], list[int]] = {}
        self.xy: list[tuple[float, float]] = []

    def key(self, x: float, y: float) -> tuple[int, int]:
        return math.floor(x / self.cell), math.floor(y / self.cell)

    def add(self, x: float, y: float) -> int:
        self.cells.setdefault(self.key(x, y), []).append(len(self.xy))
        self.xy.append((x, y))
        return len(self.xy) - 1

    def nearest(self, x: float, y: float, radius: float) -> tuple[float, int] | None:
        """``(distance, index)`` of the nearest point within ``radius`` (lowest index on a tie), or ``None``."""
        cx, cy = self.key(x, y)
        best = None
        for gx in (cx - 1, cx, cx + 1):
            for gy in (cy - 1, cy, cy + 1):
                for i in self.cells.get((gx, gy), ()):
                    d = math.hypot(self.xy[i][0] - x, self.xy[i][1] - y)
                    if d <= radius and (best is None or (d, i) < best):
                        best = (d, i)
        return best


@dataclass
class ImagePool:
    """The pooled keypoints of one image (see the module docstring).

    Attributes:
        size: ``(W, H)`` of the image; radius: the merge radius, pixels.
    """

    size: tuple[int, int]
    radius: float = MERGE_RADIUS
    _grid: _Grid = field(init=False, repr=False)
    _descriptors: list[np.ndarray] = field(default_factory=list, init=False, repr=False)
    _scores: list[np.ndarray] = field(default_factory=list, init=False, repr=False)
    _pixel_sizes: list[float] = field(default_factory=list, init=False, repr=False)

    def __post_init__(self):
        if not self.radius >= 0:
            raise ValueError(f"the merge radius must be at least 0 px, got {self.radius}")
        self._grid = _Grid(max(self.radius, 1.0))

    def __len__(self) -> int:
        return len(self._grid.xy)

    def assign(self, xy: np.ndarray) -> np.ndarray:
        """Tentative pooled indices of ``(K, 2)`` keypoints, the pool unchanged: a pooled keypoint
        within the radius, else ``len(self) + c`` for the c-th new keypoint, which the later ones
        within the radius join."""
        n, new = len(self), _Grid(self._grid.cell)
        out = np.empty(len(xy), np.int64)
        for k, (x, y) in enumerate(np.asarray(xy, np.float64).tolist()):
            old, fresh = self._grid.nearest(x, y, self.radius), new.nearest(x, y, self.radius)
            if old is not None and (fresh is None or old[0] <= fresh[0]):
                out[k] = old[1]
            elif fresh is not None:
                out[k] = n + fresh[1]
            else:
                out[k] = n + new.add(x, y)
        return out

    def commit(
        self,
        xy: np.ndarray,
        descriptors: np.ndarray,
        scores: np.ndarray,
        pixel_size: float,
        tentative: np.ndarray,
        keep: np.ndarray,
    ) -> np.ndarray:
        """Pool the new keypoints that the ``keep`` (``(K,)`` bool) ones among ``tentative``
        (:meth:`assign`'s indices of the ``(K, 2)`` keypoints ``xy``) use, and return the final indices
        of the kept keypoints. A new pooled keypoint is the first keypoint of its group, kept or not
        (the one :meth:`assign` compared the others with): its position, descriptor, score and
        ``pixel_size``. New groups that no kept keypoint uses are left out; the others keep their order."""
        n = len(self)
        used = np.unique(tentative[keep][tentative[keep] >= n])  # new groups in the order they were made
        groups, first = np.unique(tentative, return_index=True)  # every group's first keypoint
        rows = first[np.searchsorted(groups, used)]
        for x, y in np.asarray(xy, np.float64)[rows].tolist():
            self._grid.add(x, y)
        self._descriptors.append(descriptors[rows])
        self._scores.append(np.asarray(scores, np.float32)[rows])
        self._pixel_sizes.extend([float(pixel_size)] * len(rows))
        final = tentative[keep].copy()
        fresh = final >= n
        final[fresh] = n + np.searchsorted(used, final[fresh])
        return final

    def features(self, descriptor_template: np.ndarray) -> ImageFeatures:
        """The pool as :class:`~oetr.hloc.io.ImageFeatures`; ``uncertainty`` is the mean pixel size of
        the matcher's input in original pixels (1 without keypoints), as hloc scales its detection noise.
        ``descriptor_template`` ``(0, D)`` gives the descriptors' width and type when the pool is empty."""
        xy = np.array(self._grid.xy, np.float64).reshape(-1, 2)
        descriptors = np.concatenate([descriptor_template, *self._descriptors])
        scores = np.concatenate([np.zeros(0, np.float32), *self._scores])
        uncertainty = float(np.mean(self._pixel_sizes)) if self._pixel_sizes else 1.0
        return ImageFeatures(xy, descriptors, scores, self.size, uncertainty)


def one_to_one(index0: np.ndarray, index1: np.ndarray, scores: np.ndarray) -> np.ndarray:
    """``(K,)`` bool: matches kept by decreasing score (stable: the first on a tie) while neither
    ``index0`` nor ``index1`` of theirs is taken by a kept one."""
    keep = np.zeros(len(scores), bool)
    taken0, taken1 = set(), set()
    for k in np.argsort(-np.asarray(scores, np.float64), kind="stable").tolist():
        i, j = int(index0[k]), int(index1[k])
        if i not in taken0 and j not in taken1:
            keep[k] = True
            taken0.add(i)
            taken1.add(j)
    return keep


@dataclass
class PooledPair:
    """One pair's matches as indices into the pools.

    Attributes:
        matches: ``(M, 2)`` int64 ``(into image 0's pool, into image 1's)``, one-to-one.
        scores: ``(M,)`` float64 match scores.
        duplicates: matches dropped as the same pooled pair as a kept one (e.g. SIFT's keypoints of
            several orientations at one spot, matched to those of the other image): nothing is lost.
        conflicts: matches dropped because one of their pooled keypoints is matched otherwise in this pair.
    """

    matches: np.ndarray
    scores: np.ndarray
    duplicates: int
    conflicts: int


class FeaturePool:
    """The pooled keypoints of every image (module docstring).

    Args:
        radius: keypoints of one image closer than this (pixels, ``<=``) are one keypoint.
    """

    def __init__(self, radius: float = MERGE_RADIUS):
        if not radius >= 0:
            raise ValueError(f"the merge radius must be at least 0 px, got {radius}")
        self.radius = radius
        self.images: dict[str, ImagePool] = {}
        self._template: np.ndarray | None = None  # (0, D) descriptors: their width and type

    def add_image(self, name: str, size: tuple[int, int]) -> None:
        """Register image ``name`` of ``(W, H)`` pixels (its features are written even if nothing matches)."""
        if name not in self.images:
            self.images[name] = ImagePool((int(size[0]), int(size[1])), self.radius)

    def _descriptors(self, descriptors: np.ndarray | None, n: int, name: str) -> np.ndarray:
        if descriptors is None or descriptors.ndim != 2 or len(descriptors) != n:
            raise ValueError(f"image {name}: the matcher gave no descriptors for its {n} keypoints")
        if self._template is None:
            self._template = descriptors[:0]
        elif descriptors.shape[1] != self._template.shape[1] or descriptors.dtype != self._template.dtype:
            kind = f"{descriptors.shape[1]}-D {descriptors.dtype}"
            raise ValueError(f"image {name}: descriptors {kind}, unlike those of the other images")
        return descriptors

    def add_pair(
        self, name0: str, name1: str, matches: Matches, pixel_sizes: tuple[float, float] = (1.0, 1.0)
    ) -> PooledPair:
        """Pool the matched keypoints of a pair (both images registered first, :meth:`add_image`).

        Args:
            matches: keypoints in original pixels (COLMAP convention) with descriptors (and detection
                scores: zeros without), e.g. :attr:`oetr.guidance.matching.PairMatches.matches`.
            pixel_sizes: original pixels per pixel of what the matcher saw of each image (for hloc's
                keypoint ``uncertainty``; ``1 / Window.scale``).
        Raises:
            ValueError: a pair of one image with itself, or matches without descriptors.
        """
        if name0 == name1:
            raise ValueError(f"pair {name0} {name1}: an image cannot be matched with itself")
        pools, chosen = (self.images[name0], self.images[name1]), []
        sides = (
            (name0, matches.kpts0, matches.descriptors0, matches.keypoint_scores0, matches.matches[:, 0]),
            (name1, matches.kpts1, matches.descriptors1, matches.keypoint_scores1, matches.matches[:, 1]),
        )
        for name, kpts, descriptors, scores, index in sides:
            descriptors = self._descriptors(descriptors, len(kpts), name)
            scores = np.zeros(len(kpts), np.float32) if scores is None else scores
            chosen.append((kpts[index], descriptors[index], np.asarray(scores)[index]))
        tentative = [pool.assign(xy) for pool, (xy, _, _) in zip(pools, chosen, strict=True)]
        keep = one_to_one(tentative[0], tentative[1], matches.scores)
        final = [
            pool.commit(xy, desc, score, pixel_size, t, keep)
            for pool, (xy, desc, score), pixel_size, t in zip(pools, chosen, pixel_sizes, tentative, strict=True)
        ]
        pooled = np.stack(final, axis=1).reshape(-1, 2)
        kept = set(zip(tentative[0][keep].tolist(), tentative[1][keep].tolist(), strict=True))
        dropped = zip(tentative[0][~keep].tolist(), tentative[1][~keep].tolist(), strict=True)
        duplicates = sum(pair in kept for pair in dropped)
        scores = np.asarray(matches.scores, np.float64)[keep]
        return PooledPair(pooled, scores, duplicates, int((~keep).sum()) - duplicates)

    def features(self) -> dict[str, ImageFeatures]:
        """Every registered image's pooled features, in the order of registration."""
        template = self._template if self._template is not None else np.zeros((0, 0), np.float32)
        return {name: pool.features(template) for name, pool in self.images.items()}
