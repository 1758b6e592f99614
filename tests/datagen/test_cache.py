"""The byte-bounded LRU cache (datagen.cache) and its use for the depth maps of PairScorer."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from datagen.cache import ByteLRU
from datagen.errors import BadInputError
from datagen.scene import DEPTH_READERS, View
from datagen.training_pairs.overlap import PairScorer
from oetr.geometry.cameras import Camera, Pose


def test_drops_the_least_recently_used_beyond_the_budget():
    cache = ByteLRU(10, size_of=len)
    for key in "abc":
        cache.put(key, b"xxxx")  # 12 bytes > 10: "a" goes
    assert "a" not in cache and "b" in cache and "c" in cache and cache.nbytes == 8
    assert cache.get("b") == b"xxxx"  # "b" is now the most recent: "c" goes next
    cache.put("d", b"yyyy")
    assert sorted(k for k in "abcd" if k in cache) == ["b", "d"] and len(cache) == 2
    assert cache.get("c") is None and cache.get("c", b"") == b""


def test_keeps_min_items_whatever_their_size():
    cache = ByteLRU(5, size_of=len, min_items=2)
    cache.put(0, b"123456")
    cache.put(1, b"123456")  # 12 bytes, but the two newest stay
    assert len(cache) == 2 and cache.nbytes == 12
    cache.put(2, b"1")
    assert 0 not in cache and 1 in cache and 2 in cache and cache.nbytes == 7  # over budget, but 2 items
    none_kept = ByteLRU(5, size_of=len, min_items=0)
    none_kept.put(0, b"123456")
    assert len(none_kept) == 0 and none_kept.nbytes == 0


def test_replacing_a_value_counts_its_new_size_once():
    cache = ByteLRU(100, size_of=len)
    cache.put("a", b"x" * 30)
    cache.put("a", b"x" * 50)
    assert len(cache) == 1 and cache.nbytes == 50 and cache.get("a") == b"x" * 50


def test_get_or_compute_computes_once_and_caches_no_failure():
    cache = ByteLRU(1 << 20, size_of=lambda a: a.nbytes)
    calls = []

    def compute():
        calls.append(1)
        return np.zeros(4)

    first = cache.get_or_compute("k", compute)
    assert cache.get_or_compute("k", compute) is first and len(calls) == 1

    def fail():
        raise OSError("unreadable")

    with pytest.raises(OSError, match="unreadable"):
        cache.get_or_compute("bad", fail)
    assert "bad" not in cache and cache.nbytes == first.nbytes


def test_validation():
    with pytest.raises(ValueError, match=">= 0"):
        ByteLRU(-1, size_of=len)


@pytest.fixture
def depth_reads(monkeypatch) -> dict[str, int]:
    """Reads per depth file of views made by :func:`counted_view` (a constant map; "bad*" files fail)."""
    reads: dict[str, int] = {}

    def read(path, expected_hw):
        reads[path.name] = reads.get(path.name, 0) + 1
        if path.name.startswith("bad"):
            raise BadInputError(path, "broken depth", "bad-depth")
        return np.full(expected_hw, 5.0, np.float32)

    monkeypatch.setitem(DEPTH_READERS, "counted", read)
    return reads


def counted_view(name: str, size: int = 16) -> View:
    K = np.array([[50.0, 0, size / 2], [0, 50.0, size / 2], [0, 0, 1]])
    return View(name, Path(name), Camera(K, size, size), Pose.identity(), Path(name), "counted")


def test_pair_scorer_reads_depth_once_within_its_budget(depth_reads):
    views = [counted_view(str(k)) for k in range(3)]  # 1 KiB of float32 depth each
    scorer = PairScorer(views, stride=4, cache_bytes=2 * 1024)
    for i, j in ((0, 1), (1, 0), (0, 1)):
        scorer.score(i, j)
    assert depth_reads == {"0": 1, "1": 1}
    scorer.score(1, 2)  # three maps exceed the budget: 0, the least recently used, is dropped
    scorer.score(1, 2)
    assert depth_reads == {"0": 1, "1": 1, "2": 1}
    scorer.depth(0)
    assert depth_reads["0"] == 2


def test_pair_scorer_remembers_bad_depth_without_rereading(depth_reads):
    scorer = PairScorer([counted_view("good"), counted_view("bad")], stride=4)
    for _ in range(2):
        with pytest.raises(BadInputError, match="broken depth"):
            scorer.score(0, 1)
    assert depth_reads == {"good": 1, "bad": 1} and set(scorer.bad_views) == {1}
