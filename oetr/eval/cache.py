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

Entries are untrusted on reading (:func:`check_entry`): a file that is truncated, empty, not a zip,
from another layout, or whose arrays have the wrong shapes, dtypes, non-finite values or match indices
out of range is an *invalid* entry: logged with its file, counted (:attr:`MatchCache.invalid`, also a
miss), matched again and rewritten atomically. Not part of it: the torch
threads of the model's predictions (which may move its boxes in the last bits) and the pose estimator
and thresholds (which do not touch the matches: the estimates are cached on their own, in :attr:`MatchCache.poses`,
:mod:`oetr.eval.pose_cache`). The files, their checks and counts are :mod:`oetr.eval.entries`'.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from oetr.eval.entries import EntryFolder, InvalidEntryError
from oetr.eval.pose_cache import PoseCache
from oetr.guidance.matching import PairMatches, Window
from oetr.matchers import Matcher, Matches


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

    def load(self, identity: dict) -> CachedMatches | None:
        """The entry of ``identity``; ``None`` when absent, invalid (logged and counted), or when overwriting."""
        return self.load_entry(self.path(identity), identity, _parse)

    def store(self, identity: dict, entry: CachedMatches) -> None:
        """Write the entry of ``identity`` (:meth:`~oetr.eval.entries.EntryFolder.store_entry`)."""
        m = entry.matched.matches
        windows = [[w.x0, w.y0, w.width, w.height, w.out_width, w.out_height] for w in entry.matched.windows]
        arrays = {
            "kpts0": m.kpts0,
            "kpts1": m.kpts1,
            "matches": m.matches,
            "scores": m.scores,
            "path": np.array(entry.matched.path),
            "reason": np.array(entry.matched.reason),
            "verified": np.array(json.dumps(entry.matched.verified)),
            "windows": np.array(windows, np.int64),
            "box0": _boxes(entry.box0),
            "box1": _boxes(entry.box1),
            "seconds": np.array(entry.seconds),
        }
        self.store_entry(self.path(identity), identity, arrays)


def check_entry(data: dict[str, np.ndarray]) -> None:
    """Raise :class:`InvalidEntryError` unless the arrays of an entry are what :meth:`MatchCache.store` writes:
    ``kpts0`` ``(N, 2)`` and ``kpts1`` ``(M, 2)`` finite floats, ``matches`` ``(K, 2)`` integers indexing them,
    ``scores`` ``(K,)`` finite, ``windows`` ``(2, 6)`` integers (origin >= 0, sizes >= 1), boxes empty or
    ``(4,)`` finite, ``seconds`` a finite number >= 0."""
    k0, k1, matches, scores = data["kpts0"], data["kpts1"], data["matches"], data["scores"]
    for name, kpts in (("kpts0", k0), ("kpts1", k1)):
        if kpts.ndim != 2 or kpts.shape[1] != 2 or kpts.dtype.kind != "f" or not np.isfinite(kpts).all():
            raise InvalidEntryError(f"{name}: {kpts.dtype} {kpts.shape}, not finite (N, 2) floats")
    if matches.ndim != 2 or matches.shape[1] != 2 or matches.dtype.kind not in "iu":
        raise InvalidEntryError(f"matches: {matches.dtype} {matches.shape}, not (K, 2) integers")
    if len(matches) and (matches.min() < 0 or matches[:, 0].max() >= len(k0) or matches[:, 1].max() >= len(k1)):
        raise InvalidEntryError(f"matches: indices out of range of {len(k0)} and {len(k1)} keypoints")
    if scores.shape != (len(matches),) or scores.dtype.kind != "f" or not np.isfinite(scores).all():
        raise InvalidEntryError(f"scores: {scores.dtype} {scores.shape}, not {len(matches)} finite floats")
    windows = data["windows"]
    whole = windows.shape == (2, 6) and windows.dtype.kind in "iu"
    if not whole or (windows[:, :2] < 0).any() or (windows[:, 2:] < 1).any():
        raise InvalidEntryError(f"windows: {windows.dtype} {windows.shape}, not two windows of whole pixels")
    for name in ("box0", "box1"):
        box = data[name]
        if box.shape not in ((0,), (4,)) or not np.isfinite(box).all():
            raise InvalidEntryError(f"{name}: {box.shape}, not empty or 4 finite numbers")
    seconds = data["seconds"]
    if seconds.shape != () or not np.isfinite(seconds) or seconds < 0:
        raise InvalidEntryError("seconds: not a finite number >= 0")


def _parse(arrays: dict[str, np.ndarray]) -> CachedMatches:
    """The match entry of checked ``arrays`` (:func:`check_entry`)."""
    try:
        check_entry(arrays)
        text = {k: str(arrays[k]) for k in ("path", "reason", "verified") if k in arrays}
        # Entries written before the guidance check have neither reason nor verified (nor a check in their identity).
        verified = json.loads(text["verified"]) if "verified" in text else None
        matching_path = text["path"]
    except KeyError as e:
        raise InvalidEntryError(f"no {e} array") from e
    except json.JSONDecodeError as e:
        raise InvalidEntryError(f"verified: not JSON ({e})") from e
    matches = Matches(arrays["kpts0"], arrays["kpts1"], arrays["matches"].astype(np.int64), arrays["scores"])
    windows = tuple(Window(*(int(v) for v in w)) for w in arrays["windows"])
    boxes = [arrays[k] if arrays[k].size else None for k in ("box0", "box1")]
    matched = PairMatches(matches, matching_path, windows, text.get("reason", ""), verified)
    return CachedMatches(boxes[0], boxes[1], matched, float(arrays["seconds"]))
