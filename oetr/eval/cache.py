"""Matches cached per (pair, overlap mode, matcher and matching settings), so that re-running a report,
adding a mode or changing the pose estimator does not match again (glue-factory's predictions/results
split: matching writes predictions once, the metrics are recomputed from them).

An entry is one ``.npz`` file (no pickles) ``<folder>/<mode>/<pair key>-<digest>.npz`` holding the
keypoints, matches and scores (original pixels), the matching path (with its reason and what a guidance
check verified), the two windows the matcher saw,
the guiding boxes and the seconds the boxes and matching took. ``digest`` is the SHA-256 of the entry's
*identity*, a JSON object of everything the matches depend on (:func:`entry_identity`): the pair (its
key and a digest of both images' pixels), the mode, the matcher's settings
(:attr:`oetr.matchers.FeatureMatcher.settings`), the matching settings, and the overlap source: the
ground-truth boxes for ``gt``, a digest of the network's weights and configuration for ``model``, the
first pass's settings for ``matches``. The identity is stored in the entry too and compared on
loading, so an entry is used only for exactly the inputs it was made from. Not part of it: the torch
threads of the model's predictions (which may move its boxes in the last bits) and the pose estimator
and thresholds (which do not touch the matches).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from oetr.data.record_checks import file_stem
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
    """A short digest of the pixels (and shapes) of ``images``."""
    h = hashlib.sha256()
    for image in images:
        h.update(str(image.shape).encode())
        h.update(np.ascontiguousarray(image).data)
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
    """The JSON-able identity of a cache entry (see the module docstring); ``images`` is
    :func:`image_digest` of the pair's images, ``overlap`` the mode's overlap source."""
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


class MatchCache:
    """Cache entries in ``folder``; with ``overwrite``, every entry asked for is recomputed and rewritten.

    :attr:`hits` and :attr:`misses` count the lookups of this object.
    """

    def __init__(self, folder: str | Path, overwrite: bool = False):
        self.folder = Path(folder)
        self.overwrite = overwrite
        self.hits = 0
        self.misses = 0

    def path(self, identity: dict) -> Path:
        """Where the entry of ``identity`` lives."""
        text = json.dumps(identity, sort_keys=True)
        digest = hashlib.sha256(text.encode()).hexdigest()[:20]
        return self.folder / file_stem(identity["mode"]) / f"{file_stem(identity['pair'])}-{digest}.npz"

    def load(self, identity: dict) -> CachedMatches | None:
        """The entry of ``identity``; ``None`` when absent, unreadable, made from other inputs, or when
        overwriting."""
        path = self.path(identity)
        entry = None if self.overwrite else _read(path, json.dumps(identity, sort_keys=True))
        if entry is None:
            self.misses += 1
        else:
            self.hits += 1
        return entry

    def store(self, identity: dict, entry: CachedMatches) -> None:
        """Write the entry of ``identity`` (atomically: a half-written file is never read)."""
        path = self.path(identity)
        path.parent.mkdir(parents=True, exist_ok=True)
        m = entry.matched.matches
        windows = [[w.x0, w.y0, w.width, w.height, w.out_width, w.out_height] for w in entry.matched.windows]
        arrays = {
            "identity": np.array(json.dumps(identity, sort_keys=True)),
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
        partial = path.with_name(path.name + f".{os.getpid()}.tmp")
        with open(partial, "wb") as f:
            np.savez(f, **arrays)
        os.replace(partial, path)


def _read(path: Path, identity: str) -> CachedMatches | None:
    try:
        with np.load(path, allow_pickle=False) as data:
            if str(data["identity"]) != identity:
                return None
            matches = Matches(data["kpts0"], data["kpts1"], data["matches"], data["scores"])
            windows = tuple(Window(*(int(v) for v in w)) for w in data["windows"])
            boxes = [data[k] if data[k].size else None for k in ("box0", "box1")]
            # Entries written before the guidance check have neither field (and no check in their identity).
            reason = str(data["reason"]) if "reason" in data else ""
            verified = json.loads(str(data["verified"])) if "verified" in data else None
            matched = PairMatches(matches, str(data["path"]), windows, reason, verified)
            return CachedMatches(boxes[0], boxes[1], matched, float(data["seconds"]))
    except (OSError, KeyError, ValueError):  # absent, truncated or from another layout: recompute
        return None
