"""Matches cached per (pair, overlap mode, matcher and matching settings), so that re-running a report,
adding a mode or changing the pose estimator does not match again (glue-factory's predictions/results
split: matching writes predictions once, the metrics are recomputed from them).

An entry is one ``.npz`` file (no pickles) ``<folder>/<mode>/<pair key>-<digest>.npz`` holding the
keypoints, matches and scores (original pixels), the matching path (with its reason and what a guidance
check verified), the two windows the matcher saw,
the guiding boxes and the seconds the boxes and matching took. ``digest`` is the SHA-256 of the entry's
*identity*, a JSON object of everything the matches depend on (:func:`entry_identity`): the pair (its
key and a digest of both images: :attr:`oetr.eval.pair_stream.Pair.digest`), the mode, the matcher's settings
(:attr:`oetr.matchers.FeatureMatcher.settings`), the matching settings, and the overlap source: the
ground-truth boxes for ``gt``, a digest of the network's weights and configuration for ``model``, the
first pass's settings for ``matches``. The identity is stored in the entry too and compared on
loading, so an entry is used only for exactly the inputs it was made from.

The images are identified before decoding them (:func:`encoded_digest`): the SHA-256 of the encoded
bytes the input holds (the image file's, the shard sample's) and of the quarter turns applied after
decoding (a SuperGlue rotation). Decoding is deterministic, so equal bytes and turns give the pixels
the matcher saw (a copy of a file shares its digest); changed bytes, a damaged sample, another rotation
change the key. Hashing the bytes costs about a fiftieth of decoding and hashing the pixels, and a pair
whose every entry is a hit is never decoded. A file's size and time alone would not do: shard samples
have neither, and a rewritten file may keep both. Entries of versions that keyed on the decoded pixels
are missed once (their files stay, unused). The pixel limit (``--max-pixels``) refuses images from their headers
before any lookup, and the resize to the matching resolution is part of the matching settings, so
neither is in the image digest. Pairs given decoded (tests, benchmarks) are keyed on their pixels
(:func:`image_digest`).

Entries are untrusted on reading (:func:`parse_entry`): a file that does not decode (truncated, empty, not a
zip, damaged; :mod:`oetr.eval.entries`), from another layout, or whose arrays are not exactly what
:meth:`MatchCache.store` writes for its identity (dtypes and shapes, checked before any value; finite keypoints
inside the windows the matcher saw, match indices in range, windows inside the images when their sizes are given,
the matching path and the boxes its mode allows) is an *invalid* entry: logged with its file, counted
(:attr:`MatchCache.invalid`, also a miss), matched again and rewritten atomically. Not part of it: the torch
threads of the model's predictions (which may move its boxes in the last bits) and the pose estimator
and thresholds (which do not touch the matches: the estimates are cached on their own, in :attr:`MatchCache.poses`,
:mod:`oetr.eval.pose_cache`). The files, their checks and counts are :mod:`oetr.eval.entries`'.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from oetr.eval.entries import EntryFolder, InvalidEntryError, check_finite, checked_array, checked_text
from oetr.eval.pose_cache import PoseCache
from oetr.guidance.check import CHECKED_PATHS, Verified
from oetr.guidance.matching import FALLBACK_DEGENERATE, FALLBACK_FEW_MATCHES, GUIDED, PLAIN, PairMatches, Window
from oetr.guidance.modes import GT, NONE
from oetr.matchers import Matcher, Matches

# The paths match_pair takes (a mode without a guidance check) and checked_match's; all but GUIDED match the
# whole images.
MATCH_PAIR_PATHS = frozenset({PLAIN, GUIDED, FALLBACK_DEGENERATE, FALLBACK_FEW_MATCHES})
# How far past the window it saw a matcher may place a keypoint, in the window's (resized) pixels: sub-pixel
# refinement can move a keypoint at the border a fraction of a pixel out.
EDGE_PIXELS = 1.0
COUNTS = frozenset(f.name for f in fields(Verified))  # what a guidance check verified in one result
Sizes = tuple[tuple[int, int], tuple[int, int]]  # ``(W, H)`` of both images
Windows = tuple[Window, Window]  # what the matcher saw of each image


@dataclass
class CachedMatches:
    """One cache entry: the boxes that guided matching (``None`` for ``none``), the matches and the
    seconds the boxes and matching took when they were computed."""

    box0: np.ndarray | None
    box1: np.ndarray | None
    matched: PairMatches
    seconds: float


def image_digest(*images: np.ndarray) -> str:
    """A short digest of the pixels (and shapes) of decoded ``images``."""
    h = hashlib.sha256()
    for image in images:
        h.update(str(image.shape).encode())
        h.update(np.ascontiguousarray(image).data)
    return h.hexdigest()[:24]


def encoded_digest(*images: tuple[bytes | np.ndarray, int]) -> str:
    """A short digest of encoded images, each ``(bytes, quarter turns applied after decoding)``: what
    decides the pixels of an input's image (module docstring). Lengths are hashed too, so that the
    byte strings cannot run into each other."""
    h = hashlib.sha256(b"encoded")  # never the digest of decoded pixels
    for data, turns in images:
        view = memoryview(data).cast("B")
        h.update(f"{len(view)} {turns % 4};".encode())
        h.update(view)
    return h.hexdigest()[:24]


def model_digest(model) -> str:
    """A short digest of a torch module's configuration (``conf``, when it has one) and every tensor of
    its state dict: two checkpoints with the same weights share cache entries."""
    h = hashlib.sha256(repr(getattr(model, "conf", None)).encode())
    for name, tensor in model.state_dict().items():
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:24]


def entry_identity(pair_key: str, images: str, mode: str, matcher: dict, matching: dict, overlap) -> dict:
    """The JSON-able identity of a cache entry (see the module docstring); ``images`` is the pair's
    :attr:`~oetr.eval.pair_stream.Pair.digest`, ``overlap`` the mode's overlap source."""
    return {
        "pair": pair_key,
        "images": images,
        "mode": mode,
        "matcher": matcher,
        "matching": matching,
        "overlap": overlap,
    }


def matcher_settings(matcher: Matcher) -> dict:
    """The settings a cached match is keyed on (:attr:`oetr.matchers.FeatureMatcher.settings`).

    Raises:
        ValueError: a matcher that does not record them (assembled by hand, not by ``make_matcher``).
    """
    settings = getattr(matcher, "settings", None)
    if settings is None:
        raise ValueError("the match cache needs a matcher that records its settings (oetr.matchers.make_matcher)")
    return settings


def _boxes(box: np.ndarray | None) -> np.ndarray:
    return np.zeros(0) if box is None else np.asarray(box, np.float64)


class MatchCache(EntryFolder):
    """Match entries in ``folder`` (:class:`~oetr.eval.entries.EntryFolder`: counted hits, misses, unusable
    and unwritten entries, ``overwrite``), and the pose estimates made from them in :attr:`poses`
    (``<folder>/poses``, :class:`~oetr.eval.pose_cache.PoseCache`)."""

    def __init__(self, folder: str | Path, overwrite: bool = False):
        super().__init__(folder, overwrite)
        self.poses = PoseCache(self.folder / "poses", overwrite, self.warned)

    def path(self, identity: dict) -> Path:
        """Where the entry of ``identity`` lives."""
        return self.entry_path(identity["pair"], identity, subfolder=identity["mode"])

    def load(self, identity: dict, sizes: Sizes | None = None) -> CachedMatches | None:
        """The entry of ``identity``; ``None`` when absent, invalid (logged and counted), or when overwriting.
        ``sizes``: the pair's ``(W, H)`` image sizes, when known (the entry's windows must lie inside them)."""
        return self.load_entry(self.path(identity), identity, lambda arrays: parse_entry(arrays, identity, sizes))

    def store(self, identity: dict, entry: CachedMatches) -> None:
        """Write the entry of ``identity`` (:meth:`~oetr.eval.entries.EntryFolder.store_entry`)."""
        m = entry.matched.matches
        windows = [[w.x0, w.y0, w.width, w.height, w.out_width, w.out_height] for w in entry.matched.windows]
        arrays = {  # exactly the dtypes parse_entry accepts
            "kpts0": np.asarray(m.kpts0, np.float64),
            "kpts1": np.asarray(m.kpts1, np.float64),
            "matches": np.asarray(m.matches, np.int64),
            "scores": np.asarray(m.scores, np.float64),
            "path": np.array(entry.matched.path),
            "reason": np.array(entry.matched.reason),
            "verified": np.array(json.dumps(entry.matched.verified)),
            "windows": np.array(windows, np.int64),
            "box0": _boxes(entry.box0),
            "box1": _boxes(entry.box1),
            "seconds": np.array(entry.seconds),
        }
        self.store_entry(self.path(identity), identity, arrays)


def parse_entry(arrays: dict[str, np.ndarray], identity: dict, sizes: Sizes | None = None) -> CachedMatches:
    """The match entry of ``arrays``, which must be what :meth:`MatchCache.store` writes for ``identity`` (each
    array's dtype and shape checked before its values); raises :class:`InvalidEntryError` naming the first array
    that is not:

    * ``path`` a path of the mode: ``plain`` in ``none``, one of :data:`~oetr.guidance.check.CHECKED_PATHS` with a
      guidance check (in the identity's matching settings), else one of :data:`MATCH_PAIR_PATHS`; ``reason`` a
      string; ``verified`` JSON: with a check ``{"plain": counts}`` and maybe ``"guided"``, counts
      ``{"inliers", "cells"}`` integers >= 0, else null (entries written before the guidance check have neither
      reason nor verified, nor a check in their identity);
    * ``windows`` ``(2, 6)`` int64 :class:`~oetr.guidance.matching.Window` fields (origin >= 0, sizes >= 1), inside
      ``sizes`` when given, no output side beyond the identity's long side, whole images on every path but guided;
    * ``kpts0`` ``(N, 2)`` and ``kpts1`` ``(M, 2)`` finite float64 pixels inside their windows (up to
      :data:`EDGE_PIXELS`), ``matches`` ``(K, 2)`` int64 indexing them, ``scores`` ``(K,)`` finite float64;
    * ``box0``, ``box1`` float64, empty or ``(4,)`` finite: empty in the ``none`` mode, the identity's in ``gt``;
    * ``seconds`` a finite float64 >= 0.
    """
    checked = "check" in identity["matching"]
    path = checked_text(arrays, "path")
    paths = {PLAIN} if identity["mode"] == NONE else CHECKED_PATHS if checked else MATCH_PAIR_PATHS
    if path not in paths:
        raise InvalidEntryError(f"path: {path!r:.60}, not a matching path of the {identity['mode']} mode")
    reason = checked_text(arrays, "reason") if "reason" in arrays else ""
    windows = _windows(arrays, path, identity["matching"]["long_side"], sizes)
    matched = PairMatches(_matches(arrays, windows), path, windows, reason, _verified(arrays, checked))
    box0, box1 = _guiding_boxes(arrays, identity)
    seconds = checked_array(arrays, "seconds", np.float64, ())
    if not (np.isfinite(seconds) and seconds >= 0):
        raise InvalidEntryError("seconds: not a finite number >= 0")
    return CachedMatches(box0, box1, matched, float(seconds))


def _windows(arrays: dict[str, np.ndarray], path: str, long_side: int | None, sizes: Sizes | None) -> Windows:
    """The two windows of an entry matched on ``path`` at ``long_side`` (:func:`parse_entry`)."""
    values = checked_array(arrays, "windows", np.int64, (2, 6))
    if (values[:, :2] < 0).any() or (values[:, 2:] < 1).any():
        raise InvalidEntryError("windows: not two windows of whole pixels (origin >= 0, sizes >= 1)")
    windows = tuple(Window(*(int(v) for v in row)) for row in values)  # Python ints: forged values cannot overflow
    for k, w in enumerate(windows):
        if sizes is not None and (w.x0 + w.width > sizes[k][0] or w.y0 + w.height > sizes[k][1]):
            raise InvalidEntryError(f"windows: {w} reaches past its {sizes[k][0]}x{sizes[k][1]} image")
        if long_side is not None and max(w.out_width, w.out_height) > long_side:
            raise InvalidEntryError(f"windows: {w} is matched beyond the long side {long_side}")
        whole = sizes[k] if sizes is not None else (w.width, w.height)
        if path != GUIDED and w != Window.whole(*whole, long_side):
            raise InvalidEntryError(f"windows: {w} is not the whole image that the {path} path matches")
    return windows


def _matches(arrays: dict[str, np.ndarray], windows: Windows) -> Matches:
    """The keypoints, matches and scores of an entry whose matcher saw ``windows`` (:func:`parse_entry`)."""
    kpts = [checked_array(arrays, name, np.float64, (None, 2)) for name in ("kpts0", "kpts1")]
    matches = checked_array(arrays, "matches", np.int64, (None, 2))
    scores = checked_array(arrays, "scores", np.float64, (len(matches),))
    for k, (points, window) in enumerate(zip(kpts, windows, strict=True)):
        check_finite(f"kpts{k}", points)
        _check_inside(f"kpts{k}", points, window)
    check_finite("scores", scores)
    if len(matches) and ((matches < 0).any() or (matches >= [len(kpts[0]), len(kpts[1])]).any()):
        raise InvalidEntryError(f"matches: indices out of range of {len(kpts[0])} and {len(kpts[1])} keypoints")
    return Matches(kpts[0], kpts[1], matches, scores)


def _check_inside(name: str, points: np.ndarray, window: Window) -> None:
    """Raise :class:`InvalidEntryError` unless ``(N, 2)`` pixels lie in ``window`` (up to :data:`EDGE_PIXELS`)."""
    margin = EDGE_PIXELS / window.scale  # (2,) original pixels
    low = np.array([window.x0, window.y0]) - margin
    high = np.array([window.x0 + window.width, window.y0 + window.height]) + margin
    if ((points < low) | (points > high)).any():
        raise InvalidEntryError(f"{name}: keypoints outside the window {window} the matcher saw")


def _verified(arrays: dict[str, np.ndarray], checked: bool) -> dict[str, dict[str, int]] | None:
    """What the guidance check of an entry verified (:attr:`~oetr.guidance.matching.PairMatches.verified`); ``None``
    for an entry matched without one (``checked``: the identity has one)."""
    if "verified" not in arrays and not checked:  # written before the guidance check
        return None
    text = checked_text(arrays, "verified")
    try:
        verified = json.loads(text)
    except (ValueError, RecursionError) as e:  # RecursionError: deeply nested JSON
        raise InvalidEntryError(f"verified: not JSON ({e})") from e
    results = isinstance(verified, dict) and "plain" in verified and set(verified) <= {"plain", "guided"}
    if checked and not (results and all(_is_counts(v) for v in verified.values())):
        raise InvalidEntryError(f"verified: {str(verified)[:60]}, not the plain (and guided) counts of a check")
    if not checked and verified is not None:
        raise InvalidEntryError(f"verified: {str(verified)[:60]}, for a mode matched without a check")
    return verified


def _is_counts(value) -> bool:
    """Whether ``value`` is one result's :class:`~oetr.guidance.check.Verified` as a dict."""
    return (
        isinstance(value, dict)
        and set(value) == COUNTS
        and all(type(n) is int and n >= 0 for n in value.values())  # type(): not a bool
    )


def _guiding_boxes(arrays: dict[str, np.ndarray], identity: dict) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The boxes that guided an entry of ``identity``, ``None`` for none (:func:`parse_entry`)."""
    boxes = [checked_array(arrays, name, np.float64, (None,)) for name in ("box0", "box1")]
    for k, box in enumerate(boxes):
        if len(box) not in (0, 4):
            raise InvalidEntryError(f"box{k}: {box.shape}, not empty or 4 numbers")
        check_finite(f"box{k}", box)
    mode = identity["mode"]
    if mode == NONE and any(len(box) for box in boxes):
        raise InvalidEntryError("box0, box1: the none mode matches without boxes")
    truths = identity["overlap"]
    if mode == GT and not all(np.array_equal(box, truth) for box, truth in zip(boxes, truths, strict=True)):
        raise InvalidEntryError("box0, box1: not the pair's ground-truth boxes of its identity")
    return boxes[0] if len(boxes[0]) else None, boxes[1] if len(boxes[1]) else None
