"""Feature extraction on images too large to extract whole: a grid of overlapping tiles, one at a time.

OpenCV SIFT builds a float32 scale space of the image doubled in size: about 215 bytes per input
pixel (measured: 5.1 GB for a 24 MP photo, so some 11 GB for 50 MP). Resizing the photo to a
manageable size instead throws away the fine detail a survey photo is taken for.
:class:`TiledExtractor` runs the wrapped extractor on one tile at a time, so memory is that of one
tile (plus the uint8 image the caller holds), at native resolution (``bench/tiles.py``: 0.4 GB
beside the images for SIFT on a 24 MP pair, 1.35 times the whole image's time, the same matches).

Each tile owns its *core*: the tile less half the overlap on every side that borders another tile.
Cores partition the image, so a keypoint is kept from exactly one tile (no duplicates) and every
point of the image is at least ``overlap / 2`` pixels inside the tile that owns it (no seam: what
is detected there is what the whole image would give, as long as the feature's support fits in that
margin). Tile origins are multiples of :data:`TILE_ALIGN` pixels, so that the decimated octaves of a
tile sample the same pixels as those of the whole image: SIFT then finds the very keypoints and
descriptors of the whole image (to float precision, checked by ``tests/oetr/matchers/test_tiled.py``), except
features larger than the margin (descriptor radius about ``10.6 * size / 2`` pixels) and octaves
that do not fit in a tile.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from oetr.matchers.base import Extractor, FeatureMatcher, Features

TILE_ALIGN = 32
"""Tile origins are multiples of this (pixels): octaves 0 to 5 of a tile then sample the whole image's
pixel grid (octave ``o`` keeps every ``2**o``-th pixel), and a network's stride-16/32 cells line up."""


@dataclass(frozen=True)
class Tile:
    """One tile of a grid: pixels ``[x0, x1) x [y0, y1)`` of the image; it owns the keypoints whose
    COLMAP coordinates lie in its core ``[cx0, cx1) x [cy0, cy1)`` (infinite on the image's sides)."""

    x0: int
    y0: int
    x1: int
    y1: int
    cx0: float
    cy0: float
    cx1: float
    cy1: float

    def owns(self, xy: np.ndarray) -> np.ndarray:
        """``(N,)`` bool: which of the ``(N, 2)`` image-coordinate keypoints lie in the core."""
        x, y = xy[:, 0], xy[:, 1]
        return (x >= self.cx0) & (x < self.cx1) & (y >= self.cy0) & (y < self.cy1)

    def core_area(self, width: int, height: int) -> float:
        """Area of the core (pixels^2), clipped to a ``width x height`` image."""
        return (min(self.cx1, width) - max(self.cx0, 0)) * (min(self.cy1, height) - max(self.cy0, 0))


def _spans(length: int, tile_size: int, overlap: int) -> list[tuple[int, int, float, float]]:
    """Tiles along one axis of ``length`` pixels: ``(start, stop, core_start, core_stop)`` each.

    The fewest tiles of at most ``tile_size`` pixels that cover the axis with neighbours overlapping
    by exactly ``overlap``, all of one size (the last one may be shorter) and aligned starts: as
    little extra work as the alignment allows. A core boundary sits in the middle of each overlap.
    """
    if length <= tile_size:
        return [(0, length, -math.inf, math.inf)]
    count = math.ceil((length - overlap) / ((tile_size - overlap) // TILE_ALIGN * TILE_ALIGN))
    step = math.ceil((length - overlap) / count / TILE_ALIGN) * TILE_ALIGN  # tiles of step + overlap <= tile_size
    starts = [i * step for i in range(count)]
    bounds = [-math.inf] + [s + overlap / 2 for s in starts[1:]] + [math.inf]
    return [(s, min(s + step + overlap, length), bounds[i], bounds[i + 1]) for i, s in enumerate(starts)]


def tile_grid(width: int, height: int, tile_size: int, overlap: int) -> list[Tile]:
    """The tiles of a ``width x height`` image, row by row (one tile when both sides fit).

    Raises:
        ValueError: a negative overlap, or a ``tile_size`` that leaves no aligned step beyond it.
    """
    if tile_size - overlap < TILE_ALIGN or overlap < 0:
        raise ValueError(f"tile_size {tile_size} must exceed overlap {overlap} by at least {TILE_ALIGN} px")
    return [
        Tile(x0, y0, x1, y1, cx0, cy0, cx1, cy1)
        for y0, y1, cy0, cy1 in _spans(height, tile_size, overlap)
        for x0, x1, cx0, cx1 in _spans(width, tile_size, overlap)
    ]


def _quotas(total: int, areas: list[float]) -> list[int]:
    """``total`` split in proportion to ``areas``, whole numbers summing to ``total`` (largest remainders)."""
    shares = np.array(areas) * total / sum(areas)
    quotas = np.floor(shares).astype(int)
    quotas[np.argsort(quotas - shares, kind="stable")[: total - quotas.sum()]] += 1
    return quotas.tolist()


@dataclass
class TiledExtractor:
    """An :class:`~oetr.matchers.base.Extractor` that runs ``extractor`` on overlapping tiles of a large image.

    An image whose long side is at most ``tile_size`` goes to ``extractor`` as it is (the very same
    :class:`Features`). A larger one is split by :func:`tile_grid`; each tile's keypoints are shifted
    to image coordinates (COLMAP convention, like the wrapped extractor's) and kept in the tile
    owning them; the output keeps the wrapped extractor's budget, ``extractor.max_keypoints`` over
    the whole image, with descriptors and scores aligned to the keypoints.

    Attributes:
        extractor: any extractor with a ``max_keypoints`` budget (and, for ``budget="area"``, a
            ``with_budget(n)`` method returning a copy with another budget: SIFT, ORB, DISK).
        tile_size: the longest tile side (pixels). 2048 by default: SIFT peaks at about 0.9 GB on a
            2048 x 2048 tile (0.23 GB at 1024), is faster per pixel than on smaller tiles (0.67
            against 0.85 s/MP measured on one core), and the 256-pixel overlap then adds 27 % to
            the pixels of a 24 MP image (63 % with 1024-px tiles, 4 % with 4096).
        overlap: overlap of neighbouring tiles (pixels); every kept keypoint lies at least
            ``overlap / 2`` from its tile's inner edges. 256 by default: a SIFT keypoint's descriptor
            reaches about ``5.3 * size`` pixels, so those up to 24 px in size are described exactly
            as in the whole image, and larger ones with their far side cut at the tile edge.
        budget: how the keypoint budget is shared between tiles.
            ``"strongest"``: each tile is extracted with the whole budget and the strongest keypoints
            by detection score across all tiles are kept, as the whole image would keep them; for
            extractors whose scores mean the same in every tile (SIFT and ORB responses and DISK
            heatmap values are computed from local pixels only).
            ``"area"``: for extractors whose scores only rank keypoints within one call (or that
            give none): each tile keeps its strongest (else first) owned keypoints up to the budget
            times its core's share of the image area (whole numbers summing to the budget), out of
            twice its tile's share asked of the extractor (``extractor.with_budget``).
    """

    extractor: Extractor
    tile_size: int = 2048
    overlap: int = 256
    budget: Literal["strongest", "area"] = "strongest"

    def __post_init__(self):
        if self.budget not in ("strongest", "area"):
            raise ValueError(f"budget must be 'strongest' or 'area', got {self.budget!r}")
        tile_grid(self.tile_size + 1, 1, self.tile_size, self.overlap)  # rejects a bad tile_size/overlap early

    @property
    def max_keypoints(self) -> int:
        """The keypoint budget over the whole image (the wrapped extractor's)."""
        return self.extractor.max_keypoints

    def with_budget(self, max_keypoints: int) -> TiledExtractor:
        """The same tiling around the wrapped extractor with another budget."""
        return replace(self, extractor=self.extractor.with_budget(max_keypoints))

    def __call__(self, image: np.ndarray) -> Features:
        """Features of an RGB uint8 ``(H, W, 3)`` image: ``(N, 2)`` float64 keypoints (pixels, COLMAP
        convention), ``(N, D)`` descriptors, ``(N,)`` scores; ``N <= max_keypoints`` once tiled (an
        image passed through gets what the extractor gives: OpenCV SIFT keeps ties at its cut)."""
        height, width = image.shape[:2]
        if max(width, height) <= self.tile_size:
            return self.extractor(image)
        tiles = tile_grid(width, height, self.tile_size, self.overlap)
        if self.budget == "strongest":
            kept = _concatenate([self._owned(self.extractor, image, t) for t in tiles])
            if kept.scores is None:
                raise ValueError("budget='strongest' needs detection scores; this extractor gives none: use 'area'")
            return _first(kept, self.max_keypoints, by_score=True)
        total, area = self.max_keypoints, width * height
        quotas = _quotas(total, [t.core_area(width, height) for t in tiles])
        kept = []
        for tile, quota in zip(tiles, quotas, strict=True):
            # Twice the tile's share, so that its core (where only part of them fall) still fills its
            # quota; detection costs the same whatever the budget (SIFT, DISK), only descriptors more.
            tile_budget = max(1, math.ceil(2 * total * (tile.x1 - tile.x0) * (tile.y1 - tile.y0) / area))
            features = self._owned(self.extractor.with_budget(tile_budget), image, tile)
            kept.append(_first(features, quota, by_score=features.scores is not None))
        return _concatenate(kept)

    @staticmethod
    def _owned(extractor: Extractor, image: np.ndarray, tile: Tile) -> Features:
        """The features ``extractor`` finds in ``tile``, in image coordinates, that the tile owns."""
        features = extractor(image[tile.y0 : tile.y1, tile.x0 : tile.x1])
        # COLMAP coordinates shift by the integer origin: tile pixel (0, 0) spans [x0, x0 + 1) in the image.
        xy = features.keypoints + np.array([tile.x0, tile.y0], np.float64)
        keep = tile.owns(xy)
        scores = None if features.scores is None else features.scores[keep]
        return Features(xy[keep], features.descriptors[keep], scores)


def _first(features: Features, count: int, by_score: bool) -> Features:
    """At most ``count`` of ``features``: the highest-scoring (ties: the earlier), else the first, in
    their original order."""
    if len(features.keypoints) <= count:
        return features
    keep = np.sort(np.argsort(-features.scores, kind="stable")[:count]) if by_score else np.arange(count)
    scores = None if features.scores is None else features.scores[keep]
    return Features(features.keypoints[keep], features.descriptors[keep], scores)


def _concatenate(parts: list[Features]) -> Features:
    scores = None if any(p.scores is None for p in parts) else np.concatenate([p.scores for p in parts])
    return Features(
        np.concatenate([p.keypoints for p in parts]), np.concatenate([p.descriptors for p in parts]), scores
    )


def tiled_matcher(matcher: FeatureMatcher, tile_size: int, overlap: int = 256) -> FeatureMatcher:
    """``matcher`` with its extractor run tile by tile on images longer than ``tile_size`` (smaller ones
    exactly as before); its :attr:`~oetr.matchers.base.FeatureMatcher.settings` record the tiling."""
    extractor = TiledExtractor(matcher.extractor, tile_size, overlap)
    settings = None if matcher.settings is None else {**matcher.settings, "tiles": [tile_size, overlap]}
    return FeatureMatcher(extractor, matcher.matcher, settings)
