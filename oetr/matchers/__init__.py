"""Local feature matchers behind one small protocol, ``match(image0, image1) -> Matches``, built by name.

A matcher is a feature extractor plus a descriptor matcher (:class:`FeatureMatcher`,
:mod:`oetr.matchers.base`); the registry (:data:`MATCHERS`) lists them and :func:`make_matcher` builds
every one of them through the same signature:

* ``sift``: OpenCV SIFT as COLMAP detects and describes (RootSIFT), mutual nearest neighbours with Lowe's ratio
  test (0.8), :mod:`oetr.matchers.opencv`;
* ``colmap-sift``: COLMAP's own SIFT (pycolmap's CPU extractor), matched as COLMAP matches (mutual nearest
  neighbours, ratio 0.8 on descriptor angles, at most 0.7 rad), :mod:`oetr.matchers.colmap`: for structure from
  motion (``datagen reconstruct``'s default);
* ``orb``: OpenCV ORB, mutual nearest neighbours in Hamming distance;
* ``disk``: DISK (kornia, pretrained "depth" weights), mutual nearest neighbours, :mod:`oetr.matchers.learned`;
* ``disk+lightglue``: DISK matched by LightGlue (kornia, the DISK-trained weights).

Keypoints are pixels in COLMAP's convention (``(0, 0)`` is the top-left corner of the top-left pixel).
Every matcher records its :attr:`FeatureMatcher.settings`, which the match cache keys on.

May import: :mod:`oetr.utils`.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import asdict, dataclass, is_dataclass
from pathlib import Path

from oetr.matchers.base import Extractor, FeatureMatcher, Features, Matcher, Matches
from oetr.matchers.nearest import NearestNeighbour, hamming_distances, l2_distances, mutual_nearest_neighbours
from oetr.matchers.opencv import ORB, SIFT
from oetr.utils.device import torch_device

__all__ = [
    "MATCHERS",
    "ORB",
    "SIFT",
    "Extractor",
    "FeatureMatcher",
    "Features",
    "Matcher",
    "MatcherSettings",
    "Matches",
    "NearestNeighbour",
    "hamming_distances",
    "l2_distances",
    "make_matcher",
    "mutual_nearest_neighbours",
]


@dataclass(frozen=True)
class MatcherSettings:
    """What :func:`make_matcher` hands every registered builder.

    Attributes:
        max_keypoints: keypoint budget per image (the registry entry's default filled in).
        device: torch device of a learned matcher (classical ones run on OpenCV's CPU code).
        weights: the extractor's weights file (learned matchers; the wheel's by default).
        lightglue_weights: the LightGlue weights file (``disk+lightglue``; the wheel's by default).
    """

    max_keypoints: int
    device: str | None = None
    weights: Path | None = None
    lightglue_weights: Path | None = None


@dataclass(frozen=True)
class MatcherEntry:
    """A registered matcher: its builder, default keypoint budget and which weights files it reads."""

    build: Callable[[MatcherSettings], FeatureMatcher]
    max_keypoints: int
    weight_files: tuple[str, ...] = ()  # names of MatcherSettings fields it reads


def _sift(o: MatcherSettings) -> FeatureMatcher:
    return FeatureMatcher(SIFT(o.max_keypoints), NearestNeighbour("l2", 0.8))


def _colmap_sift(o: MatcherSettings) -> FeatureMatcher:
    from oetr.matchers.colmap import ColmapSIFT

    return FeatureMatcher(ColmapSIFT(o.max_keypoints), NearestNeighbour("angle", 0.8, max_angle=0.7))


def _orb(o: MatcherSettings) -> FeatureMatcher:
    return FeatureMatcher(ORB(o.max_keypoints), NearestNeighbour("hamming"))


def _disk(o: MatcherSettings) -> FeatureMatcher:
    from oetr.matchers.learned import DISK

    return FeatureMatcher(DISK(o.max_keypoints, o.weights, o.device), NearestNeighbour("l2"))


def _disk_lightglue(o: MatcherSettings) -> FeatureMatcher:
    from oetr.matchers.learned import DISK, LightGlue

    return FeatureMatcher(DISK(o.max_keypoints, o.weights, o.device), LightGlue(o.lightglue_weights, device=o.device))


MATCHERS: dict[str, MatcherEntry] = {
    "sift": MatcherEntry(_sift, 8192),  # COLMAP's max_num_features
    "colmap-sift": MatcherEntry(_colmap_sift, 8192),  # places (up to two orientations each), as COLMAP counts
    "orb": MatcherEntry(_orb, 4096),
    "disk": MatcherEntry(_disk, 2048, ("weights",)),
    "disk+lightglue": MatcherEntry(_disk_lightglue, 2048, ("weights", "lightglue_weights")),
}


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def make_matcher(
    name: str,
    *,
    max_keypoints: int | None = None,
    device: str | None = None,
    weights: str | Path | None = None,
    lightglue_weights: str | Path | None = None,
) -> FeatureMatcher:
    """The matcher registered as ``name`` (:data:`MATCHERS`).

    Args:
        max_keypoints: keypoints per image (``None``: the matcher's default).
        device: torch device of a learned matcher (``None``: the GPU when there is one); ignored by
            the classical ones.
        weights, lightglue_weights: weights files of a learned matcher (``None``: the wheel's).
    Raises:
        ValueError: an unknown name, a keypoint budget below 1, weights for a matcher that reads none.
        FileNotFoundError: a learned matcher whose weights are missing.
    """
    if name not in MATCHERS:
        raise ValueError(f"unknown matcher {name!r}; available: {', '.join(MATCHERS)}")
    entry = MATCHERS[name]
    if max_keypoints is not None and max_keypoints < 1:
        raise ValueError(f"a matcher needs at least one keypoint per image, got {max_keypoints}")
    files = {"weights": weights, "lightglue_weights": lightglue_weights}
    unused = [k for k, v in files.items() if v is not None and k not in entry.weight_files]
    if unused:
        raise ValueError(f"matcher {name!r} reads no {' or '.join(unused)} file")
    learned = bool(entry.weight_files)
    options = MatcherSettings(
        max_keypoints=entry.max_keypoints if max_keypoints is None else max_keypoints,
        device=str(torch_device(device)) if learned else None,
        **{k: None if v is None else Path(v) for k, v in files.items()},
    )
    matcher = entry.build(options)
    settings = {"name": name, "max_keypoints": options.max_keypoints}
    if is_dataclass(matcher.extractor):  # SIFT's threshold and descriptor, ORB's pyramid
        settings["extractor"] = {k: v for k, v in asdict(matcher.extractor).items() if k != "max_keypoints"}
    if is_dataclass(matcher.matcher):  # the distance, ratio and largest angle of nearest-neighbour matching
        settings["matching"] = asdict(matcher.matcher)
    if learned:  # what the weights and the device make of the same images
        settings["device"] = options.device
        models = [matcher.extractor, matcher.matcher]
        settings["weights"] = [_digest(m.weights_path) for m in models if hasattr(m, "weights_path")]
    matcher.settings = settings
    return matcher
