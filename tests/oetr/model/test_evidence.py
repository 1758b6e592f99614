"""Correspondence evidence: the two images' keypoints detected at once give the maps of one after the other,
and the descriptor matching is OpenCV's brute-force k-nearest matching to the bit."""

from __future__ import annotations

import pickle
import threading
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
import pytest
import torch
from matching_pairs import zoom_pair

from oetr.model import OETR
from oetr.model.evidence import MatchEvidence, keypoint_thread, two_nearest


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


class _RecordingDetector:
    """A SIFT detector that records the thread of each call."""

    def __init__(self, sift):
        self.sift, self.threads = sift, []

    def detectAndCompute(self, image, mask):
        self.threads.append(threading.get_ident())
        return self.sift.detectAndCompute(image, mask)


def test_the_network_detects_its_second_image_in_the_keypoint_thread():
    """The network's own evidence pass (what ``predict`` runs) detects both images at once: the first in the
    caller's thread, the second in :func:`keypoint_thread`, the maps those of the sequential pass."""
    evidence = OETR("lite").evidence
    image0, image1, _ = zoom_pair(factor=2)
    expected = MatchEvidence()(image0, image1)
    evidence(image0, image1)  # makes the detectors
    evidence._sift = [_RecordingDetector(sift) for sift in evidence._sift]
    for a, b in zip(evidence(image0, image1), expected, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    first, second = (detector.threads for detector in evidence._sift)
    assert first == [threading.get_ident()] and len(second) == 1
    assert second[0] == keypoint_thread().submit(threading.get_ident).result() != first[0]


def _knn_match(d0, d1):
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d0, d1, k=2)
    return (np.array([p[0].trainIdx for p in pairs]), np.float32([p[0].distance for p in pairs]),
            np.float32([p[1].distance for p in pairs]))  # fmt: skip


@pytest.mark.parametrize("seed", [0, 1])
def test_two_nearest_is_bfmatchers_knn_match_to_the_bit(seed):
    """SIFT descriptors of two related images (many near ties), with duplicated rows (exact ties)."""
    image0, image1, _ = zoom_pair(factor=2)
    rng = np.random.default_rng(seed)
    sift = cv2.SIFT_create(nfeatures=1024)
    (_, d0), (_, d1) = (sift.detectAndCompute(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY), None) for im in (image0, image1))
    d1 = np.concatenate([d1, d1[rng.integers(0, len(d1), 50)], d0[rng.integers(0, len(d0), 50)]])
    d1 = d1[rng.permutation(len(d1))]
    assert len(d0) > 300
    for got, expected in zip(two_nearest(d0, d1), _knn_match(d0, d1), strict=True):
        np.testing.assert_array_equal(got, expected)
