"""Correspondence evidence: where two images verifiably match, as maps on each image's stride-8 grid.

A network that must find the overlap of two images from their appearance alone learns it slowly:
on a CPU budget it learns the prior ("about the whole image") and little of the correspondence. So
the ``lite`` network is also given explicit, geometrically verified correspondences, computed
without parameters and without gradients: SIFT keypoints (scale and rotation invariant, which the
extreme-zoom and rotated pairs need), nearest neighbours passing Lowe's ratio test, and the
RANSAC inliers of the two-view model that explains them (:func:`oetr.geometry.two_view.verified_inliers`: a
fundamental matrix, or a homography for a planar scene). Each inlier marks the stride-8 cell of
its keypoint in both images with ``EVIDENCE_CHANNELS`` values:

0. 1 where a cell holds an inlier (0 elsewhere: absence of evidence, not evidence of absence);
1. 2. where the match lies in the *other* image, ``x / W`` and ``y / H`` in ``[0, 1]``;
3. ``log(scale_other / scale_self)`` of the two SIFT keypoints (the local zoom between the images);
4. 5. ``cos`` and ``sin`` of the keypoint orientation change towards the other image (the local roll).

Cells with several inliers hold their mean. The network learns from these where the overlap extends
(an inlier matched near the other image's border marks the border of the overlap) and how large it
is (the zoom), and falls back to appearance where there are none. Computed on the images as the
network sees them, so the result depends on the image content only, never on padding.
"""

from __future__ import annotations

import functools
import os
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
import torch

from oetr.geometry.two_view import verified_inliers
from oetr.utils.blas import blas_on_one_thread

EVIDENCE_CHANNELS = 6
CELL = 8  # pixels of a grid cell (the stride-8 feature maps)


class MatchEvidence:
    """SIFT + ratio test + verified inliers -> ``[EVIDENCE_CHANNELS, ceil(H/8), ceil(W/8)]`` maps per image.

    Args:
        max_keypoints: SIFT keypoints per image.
        ratio: Lowe's ratio test threshold.
        threshold: RANSAC inlier threshold in pixels of the images given.
        min_inliers: fewer inliers than this count as no evidence at all.
        concurrent: detect the second image's keypoints in :func:`keypoint_thread` while this thread
            detects the first's (OpenCV releases the GIL): for a single call beside other work, as in
            :meth:`oetr.model.OETR.predict`; data-loader workers, already one per core, leave it off.
    """

    def __init__(
        self,
        max_keypoints: int = 1024,
        ratio: float = 0.8,
        threshold: float = 2.0,
        min_inliers: int = 8,
        concurrent: bool = False,
    ):
        self.max_keypoints, self.ratio, self.threshold, self.min_inliers = max_keypoints, ratio, threshold, min_inliers
        self.concurrent = concurrent
        self._sift = None  # made on first use: OpenCV objects cannot be pickled (loader workers, deep copies)

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_sift": None}

    def __call__(self, image0: np.ndarray, image1: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """``(H, W, 3)`` uint8 RGB images -> their ``[EVIDENCE_CHANNELS, ceil(H/8), ceil(W/8)]`` evidence
        maps (float32 CPU tensors)."""
        maps = [np.zeros((EVIDENCE_CHANNELS, -(-g.shape[0] // CELL), -(-g.shape[1] // CELL)), np.float32)
                for g in (image0, image1)]  # fmt: skip
        inliers = self.inliers(cv2.cvtColor(image0, cv2.COLOR_RGB2GRAY), cv2.cvtColor(image1, cv2.COLOR_RGB2GRAY))
        if inliers is not None:
            (kp0, kp1), sizes = inliers, (image0.shape[1::-1], image1.shape[1::-1])
            for k, (mine, other) in enumerate(((kp0, kp1), (kp1, kp0))):
                _splat(maps[k], mine, other, sizes[1 - k])
        return torch.from_numpy(maps[0]), torch.from_numpy(maps[1])

    def inliers(self, image0: np.ndarray, image1: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Verified matches of two ``(H, W)`` uint8 grey images: ``(K, 4)`` inlier keypoints ``(x, y, size,
        angle)`` of each (x, y in OpenCV's pixel-centre coordinates, angle in degrees), row k of one matching
        row k of the other; ``None`` when there are fewer than ``min_inliers``."""
        with blas_on_one_thread():  # MAGSAC's fits and two_nearest's product: nothing left spinning
            return self._inliers(image0, image1)

    def _inliers(self, image0: np.ndarray, image1: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        if self._sift is None:
            # Without precise upscaling (oetr.matchers): its quarter-pixel bias is nothing at 8-px cells.
            # One detector per image, as the two may run at once.
            self._sift = [cv2.SIFT_create(nfeatures=self.max_keypoints) for _ in range(2)]
        sift0, sift1 = self._sift
        if self.concurrent:
            pending = keypoint_thread().submit(sift1.detectAndCompute, image1, None)
            (k0, d0), (k1, d1) = sift0.detectAndCompute(image0, None), pending.result()
        else:
            (k0, d0), (k1, d1) = sift0.detectAndCompute(image0, None), sift1.detectAndCompute(image1, None)
        if d0 is None or d1 is None or min(len(k0), len(k1)) < max(2, self.min_inliers):
            return None
        nearest, distance, second = two_nearest(d0, d1)
        good = np.flatnonzero(distance.astype(np.float64) < self.ratio * second.astype(np.float64))
        if len(good) < self.min_inliers:
            return None
        kp0, kp1 = _keypoint_array(k0)[good], _keypoint_array(k1)[nearest[good]]
        keep = verified_inliers(kp0[:, :2], kp1[:, :2], self.threshold, self.min_inliers)
        return None if keep is None else (kp0[keep], kp1[keep])


def two_nearest(d0: np.ndarray, d1: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each row of ``(N, 128)`` SIFT descriptors ``d0``: the index of its nearest row of ``d1`` ``(M, 128)``
    (``M >= 2``; ties: the lower index), its distance and the second-nearest's, ``(N,)`` each: what
    ``cv2.BFMatcher(cv2.NORM_L2).knnMatch(d0, d1, k=2)`` finds, to the bit, in a fifth of its time.

    Exact because OpenCV's SIFT descriptors are whole numbers with squared norms near 512^2: every
    ``|a|^2 + |b|^2 - 2 a.b`` here is a whole number under 2^24, so float32 holds it and its sum exactly,
    and its square root is the float32 that BFMatcher computes."""
    dist2 = cv2.gemm(d0, d1, -2.0, None, 0.0, flags=cv2.GEMM_2_T)  # OpenCV's, on this thread: no BLAS threads
    dist2 += (d0 * d0).sum(1)[:, None]
    dist2 += (d1 * d1).sum(1)[None]
    rows = np.arange(len(d0))
    nearest = dist2.argmin(1)
    distance = dist2[rows, nearest]
    dist2[rows, nearest] = np.inf
    return nearest, np.sqrt(distance), np.sqrt(dist2.min(1))


def _keypoint_array(keypoints) -> np.ndarray:
    """``(K, 4)`` float64 ``(x, y, size, angle)`` of OpenCV keypoints."""
    return np.array([(*k.pt, k.size, k.angle) for k in keypoints], np.float64).reshape(-1, 4)


def pair_evidence(
    evidence: MatchEvidence, image0: np.ndarray, image1: np.ndarray, shape0: tuple[int, int], shape1: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """:class:`MatchEvidence` of two ``(h, w, 3)`` uint8 RGB images, zero-padded to ``[C, *shape0]`` and
    ``[C, *shape1]`` cells (the stride-8 grids of padded network inputs): what a data loader hands to
    :meth:`oetr.model.OETR.forward` so that the network need not compute it."""
    maps = []
    for m, shape in zip(evidence(image0, image1), (shape0, shape1), strict=True):
        padded = torch.zeros(EVIDENCE_CHANNELS, *shape)
        padded[:, : m.shape[1], : m.shape[2]] = m
        maps.append(padded)
    return maps[0], maps[1]


def _splat(target: np.ndarray, mine: np.ndarray, other: np.ndarray, other_size: tuple[int, int]) -> None:
    """Write the evidence of inliers ``mine`` (matched to ``other`` in an image of ``other_size``
    ``(W, H)``) into ``target`` ``[C, h, w]``, averaging cells that hold several."""
    _, h, w = target.shape
    cols = np.clip(((mine[:, 0] + 0.5) // CELL).astype(int), 0, w - 1)  # +0.5: OpenCV centres -> corners
    rows = np.clip(((mine[:, 1] + 0.5) // CELL).astype(int), 0, h - 1)
    turn = np.radians(other[:, 3] - mine[:, 3])
    values = np.stack([
        np.ones(len(mine)),
        (other[:, 0] + 0.5) / other_size[0],
        (other[:, 1] + 0.5) / other_size[1],
        np.log(other[:, 2] / mine[:, 2]),
        np.cos(turn),
        np.sin(turn),
    ])  # fmt: skip
    flat = rows * w + cols
    count = np.bincount(flat, minlength=h * w).astype(np.float32)
    for c in range(EVIDENCE_CHANNELS):
        sums = np.bincount(flat, weights=values[c], minlength=h * w)
        target[c] = (sums / np.maximum(count, 1)).reshape(h, w)


@functools.cache
def evidence_thread() -> ThreadPoolExecutor:
    """The one worker thread in which :class:`oetr.model.OETR` computes evidence beside its backbone."""
    return ThreadPoolExecutor(max_workers=1, thread_name_prefix="oetr-evidence")


@functools.cache
def keypoint_thread() -> ThreadPoolExecutor:
    """The one worker thread in which a ``concurrent`` :class:`MatchEvidence` detects its second image's keypoints
    (a pool of its own: a job of :func:`evidence_thread` waits for it)."""
    return ThreadPoolExecutor(max_workers=1, thread_name_prefix="oetr-keypoints")


# A forked child (a data-loader worker) does not inherit the threads: it makes its own.
os.register_at_fork(after_in_child=evidence_thread.cache_clear)
os.register_at_fork(after_in_child=keypoint_thread.cache_clear)
