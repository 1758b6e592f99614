"""Correspondence evidence computed with the two images' keypoints detected at once: the same maps as one
after the other."""

from __future__ import annotations

import pickle
from concurrent.futures import ThreadPoolExecutor

import torch
from matching_pairs import zoom_pair

from oetr.model import OETR
from oetr.model.evidence import MatchEvidence


def test_concurrent_detection_gives_the_sequential_maps():
    image0, image1, _ = zoom_pair(factor=2)
    sequential = MatchEvidence()(image0, image1)
    concurrent = MatchEvidence(concurrent=True)
    for _ in range(2):  # the detectors are made once and reused
        for a, b in zip(concurrent(image0, image1), sequential, strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert sequential[0][0].sum() > 30  # there is evidence to compare


def test_concurrent_evidence_from_several_threads_and_after_pickling():
    """Calls from several threads at once (one model shared by a thread pool) and a pickled copy (a loader
    worker's) give the same maps."""
    image0, image1, _ = zoom_pair(factor=2)
    evidence = MatchEvidence(concurrent=True)
    expected = evidence(image0, image1)
    copy = pickle.loads(pickle.dumps(evidence))
    with ThreadPoolExecutor(3) as pool:
        results = list(pool.map(lambda e: e(image0, image1), [evidence, evidence, copy, copy]))
    for maps in results:
        for a, b in zip(maps, expected, strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_the_network_detects_keypoints_concurrently():
    assert OETR("lite").evidence.concurrent
