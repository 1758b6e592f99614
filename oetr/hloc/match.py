"""``oetr match``'s work: match every pair of a pairs file, guided by overlap boxes, into hloc's files.

For each pair in file order: decode both images, estimate their overlap boxes (``none``, ``model``
or ``matches``, :func:`oetr.guidance.modes.image_boxes`), match them (:func:`oetr.guidance.guide.guide_pair`:
the boxes' windows, or the whole images on a fallback; with ``model``, the per-pair decision of
:func:`oetr.guidance.check.checked_match`, which keeps the guided result only where it verifies better than
plain matching) and pool the matched keypoints into one
keypoint set per image (:mod:`oetr.hloc.keypoint_pool`). At the end, write ``features.h5`` and
``matches.h5`` (:mod:`oetr.hloc.io`) and ``summary.json`` into the output folder.

Keypoints (:attr:`MatchSettings.keypoints`): ``per-image`` (the default) detects every image's
keypoints once per resolution level and the windows choose which are matched
(:mod:`oetr.guidance.shared_keypoints`), so that they chain into tracks; ``per-pair`` detects them in each
pair's crops (the paper's guided matching, as ``oetr evaluate`` matches).

Every image a pair names is checked before any matching (it exists, its header gives a size within
the pixel limit), so that a bad input ends the run at once in one line naming the pairs file's line.

One module, a little over 300 lines: it is the one loop of ``oetr match`` (inputs checked, pairs matched,
keypoints pooled, files and summary written), each step a call into the module that does it.
"""

from __future__ import annotations

import json
import statistics
import time
from collections import Counter, OrderedDict
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TypeVar

import numpy as np
from tqdm import tqdm

from oetr.data.images import MAX_PIXELS, ImageFileError, image_file_size, read_image_file
from oetr.guidance.check import CHECKED_PATHS
from oetr.guidance.guide import guide_pair
from oetr.guidance.matching import FALLBACK_FEW_MATCHES, PLAIN
from oetr.guidance.modes import MATCHES, MODEL, NONE, OverlapSources, image_boxes
from oetr.guidance.settings import GuidanceSettings
from oetr.guidance.shared_keypoints import SharedKeypoints
from oetr.hloc.io import PairIndices, write_features, write_matches
from oetr.hloc.keypoint_pool import MERGE_RADIUS, FeaturePool
from oetr.hloc.match_outputs import FEATURES, MATCHES_FILE, SUMMARY, output_set
from oetr.hloc.pair_lists import PairsFile
from oetr.matchers import Matcher
from oetr.utils.files import file_digest, write_text_atomically
from oetr.utils.settings_flags import MATCHING, pixels_or_native, setting
from oetr.utils.signals import raise_if_interrupted

MATCH_MODES = (NONE, MODEL, MATCHES)  # overlap modes that need no ground truth
ALL_PATHS = (PLAIN, FALLBACK_FEW_MATCHES, *CHECKED_PATHS)  # guided, plain and every fallback, in summary order
IMAGE_CACHE = 8  # decoded images kept between pairs (sequential pairs reuse their neighbours)
PER_IMAGE, PER_PAIR = "per-image", "per-pair"
KEYPOINT_MODES = (PER_IMAGE, PER_PAIR)  # keypoints detected once per image, or in every pair's crops
T = TypeVar("T")
MAX_MERGE_RADIUS = 16.0  # px


@dataclass(frozen=True)
class MatchSettings(GuidanceSettings):
    """How every pair is matched (:class:`~oetr.guidance.settings.GuidanceSettings`, with these differences).

    Attributes:
        long_side: a pair with an image longer than this is matched as :func:`oetr.guidance.matching.match_pair`
            does with it (plain matching resizes both images to this long side, guided crops are capped
            at it); a pair of smaller images at their native size, never enlarged (as hloc's
            ``resize_max``). ``None``: native size always.
        overlap: ``none`` (whole images), ``model`` or ``matches`` (:data:`MATCH_MODES`).
        keypoints: ``per-image`` (detected once per image and level, shared by its pairs) or
            ``per-pair`` (detected in each pair's crops); see the module docstring.
        merge_radius: keypoints of one image within this many pixels are one (:mod:`oetr.hloc.keypoint_pool`).
        max_pixels: images of more pixels are refused (read from their header first).
    """

    long_side: int | None = setting(
        1024,
        "pairs with an image longer than this are matched at this long side (guided crops capped at it), smaller "
        "pairs at their size, never enlarged; 'native' keeps the images' size",
        MATCHING,
        type=pixels_or_native,
        metavar="PX",
    )
    overlap: str = NONE
    keypoints: str = setting(
        PER_IMAGE,
        "per-image (default): each image's keypoints are detected once per resolution level and the boxes choose "
        "which are matched and at which level, so that they chain into tracks; per-pair: detected in each pair's "
        "crops (the paper's guided matching)",
        MATCHING,
        choices=KEYPOINT_MODES,
    )
    merge_radius: float = setting(
        MERGE_RADIUS,
        "keypoints of one image this close (original pixels) are one keypoint",
        MATCHING,
        type=float,
        metavar="PX",
    )
    max_pixels: int = setting(
        MAX_PIXELS,
        f"refuse images of more pixels, read from their header first (default {MAX_PIXELS:,})",
        type=int,
        metavar="N",
    )

    def __post_init__(self):
        if self.overlap not in MATCH_MODES:
            raise ValueError(f"--overlap must be one of {', '.join(MATCH_MODES)}, got {self.overlap!r}")
        if self.keypoints not in KEYPOINT_MODES:
            raise ValueError(f"--keypoints must be one of {', '.join(KEYPOINT_MODES)}, got {self.keypoints!r}")
        if not 0 <= self.merge_radius <= MAX_MERGE_RADIUS:  # larger would merge an image's keypoints into a few
            raise ValueError(f"--merge-radius must lie in [0, {MAX_MERGE_RADIUS:g}] px, got {self.merge_radius:g}")
        super().__post_init__()

    def pair_long_side(self, shape0: tuple[int, ...], shape1: tuple[int, ...]) -> int | None:
        """The long side a pair of images of ``(H, W, ...)`` shapes is matched at (``None``: native): a pair of
        images no longer than ``long_side`` at their native size."""
        if self.long_side is None or max(*shape0[:2], *shape1[:2]) <= self.long_side:
            return None
        return self.long_side


class _Images:
    """Decoded RGB images by name, the last :data:`IMAGE_CACHE` kept; errors name the pairs file's line."""

    def __init__(self, folder: Path, pairs: PairsFile, max_pixels: int):
        self.folder, self.pairs, self.max_pixels = folder, pairs, max_pixels
        self.cache: OrderedDict[str, np.ndarray] = OrderedDict()

    def _at(self, line: int, read: Callable[[], T]) -> T:
        """``read()``, its :class:`~oetr.data.images.ImageFileError` naming the pairs file's line too."""
        try:
            return read()
        except ImageFileError as e:
            raise ValueError(f"{self.pairs.path}:{line}: {e}") from e

    def size(self, name: str, line: int) -> tuple[int, int]:
        """``(W, H)`` from the header (nothing decoded)."""
        return self._at(line, lambda: image_file_size(self.folder / name, self.max_pixels))

    def __call__(self, name: str, line: int) -> np.ndarray:
        """``(H, W, 3)`` uint8 RGB."""
        if name in self.cache:
            self.cache.move_to_end(name)
            return self.cache[name]
        image = self._at(line, lambda: read_image_file(self.folder / name, self.max_pixels))
        self.cache[name] = image
        if len(self.cache) > IMAGE_CACHE:
            self.cache.popitem(last=False)
        return image


def check_images(folder: Path, pairs: PairsFile, images: _Images) -> dict[str, tuple[int, int]]:
    """``{name: (W, H)}`` of every image the pairs name (in the order first named), all checked.

    Raises:
        ValueError: a missing folder or image, an undecodable or too large one, or two names that
            hloc's pair names cannot tell apart (it writes ``/`` in names as ``-``).
    """
    if not folder.is_dir():
        raise ValueError(f"{folder}: the images folder does not exist")
    sizes, spelled = {}, {}
    for pair in pairs.pairs:
        for name in (pair.name0, pair.name1):
            if name in sizes:
                continue
            sizes[name] = images.size(name, pair.line)
            other = spelled.setdefault(name.replace("/", "-"), name)
            if other != name:
                raise ValueError(
                    f"{pairs.path}:{pair.line}: images {other} and {name} get the same name in hloc's "
                    "matches file (it writes / in names as -); rename one"
                )
    return sizes


def _stats(values: list[int]) -> dict:
    if not values:
        return {"total": 0, "mean": 0.0, "median": 0.0, "min": 0, "max": 0}
    return {
        "total": int(sum(values)),
        "mean": round(statistics.fmean(values), 1),
        "median": float(statistics.median(values)),
        "min": int(min(values)),
        "max": int(max(values)),
    }


def match_pairs(
    folder: str | Path,
    pairs: PairsFile,
    out: str | Path,
    matcher: Matcher,
    settings: MatchSettings,
    sources: OverlapSources | None = None,
    *,
    progress: bool = True,
    info: dict | None = None,
) -> dict:
    """Match every pair of ``pairs`` (image names relative to ``folder``) and write ``features.h5``,
    ``matches.h5`` and ``summary.json`` into ``out``; returns the summary.

    Args:
        matcher: any :class:`~oetr.matchers.Matcher` whose matches carry descriptors (those of
            :func:`oetr.matchers.make_matcher` do); ``per-image`` keypoints need a
            :class:`~oetr.matchers.FeatureMatcher` (an extractor with a budget plus a descriptor matcher).
        sources: the model (``model``) or first pass (``matches``) of the overlap mode.
        info: what else the summary records under ``settings`` (matcher name, checkpoint, ...).
    Raises:
        ValueError: bad input (the message names the file, and the pairs file's line).
    """
    start = time.perf_counter()
    folder, out = Path(folder), Path(out)
    images = _Images(folder, pairs, settings.max_pixels)
    sizes = check_images(folder, pairs, images)
    with output_set(out) as outputs:  # held from the start: a second run into ``out`` is refused before matching
        matched = _match_all(pairs, images, sizes, matcher, settings, sources or OverlapSources(), progress)
        features, pooled, per_pair, detected = matched
        outputs.write(FEATURES, lambda path: write_features(path, features))
        counts = {name: len(f.keypoints) for name, f in features.items()}
        outputs.write(MATCHES_FILE, lambda path: write_matches(path, pooled, counts))
        run = {"images": str(folder), "pairs_file": str(pairs.path), "out": str(out)}
        recorded = {**asdict(settings), **(info or {})}
        seconds = time.perf_counter() - start
        summary = _summary(run, recorded, pairs.duplicates, per_pair, features, detected, seconds)
        summary["outputs"] = {name: file_digest(outputs.staged(name)) for name in (FEATURES, MATCHES_FILE)}
        outputs.write(SUMMARY, lambda path: write_text_atomically(path, json.dumps(summary, indent=1) + "\n"))
        outputs.commit([FEATURES, MATCHES_FILE, SUMMARY])
    return summary


def _match_all(pairs: PairsFile, images: _Images, sizes, matcher: Matcher, settings: MatchSettings, sources, progress):
    """Match every pair; returns ``(features, pooled matches, per-pair records, detected keypoints per image)``."""
    pool = FeaturePool(settings.merge_radius)
    for name, size in sizes.items():
        pool.add_image(name, size)
    shared = SharedKeypoints(matcher, settings.long_side) if settings.keypoints == PER_IMAGE else None
    pooled, per_pair = [], []
    detected: dict[str, int] = dict.fromkeys(sizes, 0)  # the most keypoints an image was matched with
    for pair in tqdm(pairs.pairs, desc="pairs", unit="pair", disable=not progress, smoothing=0.1):
        raise_if_interrupted()
        pair_start = time.perf_counter()
        image0, image1 = images(pair.name0, pair.line), images(pair.name1, pair.line)

        def boxes(image0=image0, image1=image1, pair=pair):
            try:
                return image_boxes(settings.overlap, image0, image1, sources, settings.model_threads)
            except ValueError as e:  # e.g. an image the model cannot take
                raise ValueError(f"{pairs.path}:{pair.line}: {pair.name0} {pair.name1}: {e}") from e

        pair_matcher = matcher if shared is None else shared.pair(pair.name0, pair.name1)
        result, (box0, box1) = guide_pair(pair_matcher, image0, image1, settings.overlap, boxes, settings)
        pixel_sizes = tuple(float(np.mean(1 / w.scale)) for w in result.windows)
        matched = pool.add_pair(pair.name0, pair.name1, result.matches, pixel_sizes)
        pooled.append(PairIndices(pair.name0, pair.name1, matched.matches, matched.scores))
        used = (len(result.matches.kpts0), len(result.matches.kpts1))
        for name, count in zip((pair.name0, pair.name1), used, strict=True):
            detected[name] = max(detected[name], count)
        per_pair.append(_pair_record(pair, result, (box0, box1), used, matched, time.perf_counter() - pair_start))
    return pool.features(), pooled, per_pair, detected


def _pair_record(pair, result, boxes, used: tuple[int, int], matched, seconds: float) -> dict:
    """A pair's entry of ``summary.json``'s ``per_pair``: its line and names, the path taken and why, the
    keypoints it was matched with, the matches stored (after pooling) and what pooling dropped, its boxes
    (xyxy, image pixels) and seconds."""
    return {
        "line": pair.line,
        "name0": pair.name0,
        "name1": pair.name1,
        "path": result.path,
        "reason": result.reason,
        "verified": result.verified,
        "keypoints": list(used),
        "matches": len(matched.matches),
        "duplicates": matched.duplicates,
        "conflicts": matched.conflicts,
        "boxes": [None if b is None else [round(float(v), 2) for v in b] for b in boxes],
        "seconds": round(seconds, 4),
    }


def _summary(
    run: dict, settings: dict, duplicate_lines: list, per_pair: list[dict], features: dict, detected: dict,
    seconds: float,
) -> dict:  # fmt: skip
    """``summary.json``: the run's folders (``run``), its settings, the paths taken, match and keypoint
    statistics (``detected``: the most keypoints each image was matched with), seconds and every pair's record."""
    paths = Counter(p["path"] for p in per_pair)
    keypoints = {name: len(f.keypoints) for name, f in features.items()}
    return {
        **run,
        "files": {"features": FEATURES, "matches": MATCHES_FILE},
        "settings": settings,
        "pairs": len(per_pair),
        "duplicate_lines": duplicate_lines,
        "paths": {path: paths.get(path, 0) for path in ALL_PATHS},
        "matches": {
            **_stats([p["matches"] for p in per_pair]),
            "duplicates": sum(p["duplicates"] for p in per_pair),
            "conflicts": sum(p["conflicts"] for p in per_pair),
        },
        "keypoints": {**_stats(list(keypoints.values())), "images": len(keypoints), "per_image": keypoints},
        "detected": _stats(list(detected.values())),
        "seconds": {"total": round(seconds, 3), "per_pair": round(seconds / max(len(per_pair), 1), 4)},
        "per_pair": per_pair,
    }


def summary_text(summary: dict) -> str:
    """A few lines for the terminal."""
    paths, m, k, d = summary["paths"], summary["matches"], summary["keypoints"], summary["detected"]
    taken = ", ".join(f"{path} {n}" for path, n in paths.items() if n)
    lines = [
        f"matched {summary['pairs']} pairs in {summary['seconds']['total']:.1f} s "
        f"({summary['seconds']['per_pair']:.2f} s a pair): {taken or 'no pairs'}",
        f"matches per pair: mean {m['mean']:g}, median {m['median']:g}, min {m['min']}, max {m['max']} "
        f"({m['total']} in all; after merging keypoints, {m['duplicates']} duplicates and "
        f"{m['conflicts']} conflicting matches dropped)",
        f"keypoints per image: {d['mean']:g} detected and matched on average (at most {d['max']}), "
        f"{k['mean']:g} of them matched and stored (min {k['min']}, max {k['max']}; {k['images']} images)",
    ]
    if summary["duplicate_lines"]:
        lines.append(f"skipped {len(summary['duplicate_lines'])} lines naming a pair again")
    lines.append(f"wrote {FEATURES}, {MATCHES_FILE} and {SUMMARY} into {summary['out']}")
    return "\n".join(lines)
