"""Pairs chosen by the OETR network's predicted overlap: each candidate pair's boxes, each image's best kept.

The network predicts, for a pair, one box per image around what both images see. The pair's predicted overlap is the
*smaller* of the two boxes' area fractions (each box's area over its image's), as a pair's ground-truth overlap is
``min(overlap0, overlap1)`` (the design notes' contract): a pair where one image sees a sliver of the other scores
the sliver. For a correct box it is an upper bound of the true overlap fraction (a box holds its overlap and what
lies between), in ``[0, 1]``.

Cost: one network call per candidate pair (the shipped ``lite`` network at its 384 px: SIFT evidence on both images,
the XFeat backbone and the transformer), 0.16-0.21 CPU s a pair on one core: a third to two thirds of what matching
the pair with SIFT at 640 px costs (0.29-0.59 CPU s on the sets below). Candidates therefore come from retrieval
(each image's ``K`` nearest, :mod:`oetr.pair_selection.retrieval`), not from all ``n (n - 1) / 2`` pairs.

Measured (``python bench/pairs.py``, candidates 2N): at the same N it chose no better pairs than retrieval alone.
Top-N recall of the pairs sharing most 3D points, N = 3 / 5: fountain-P11 0.85 / 0.95 (retrieval 0.94 / 1.00),
Herz-Jesus-P8 0.88 / 0.95 (0.96 / 0.95), Sceaux 0.39 / 0.65 (0.88 / 0.95), Monstree 0.77 / 0.73 (0.84 / 0.78); the
same images registered, but on Monstree at N = 3 (18 of 23 against retrieval's 23), fewer 3D points on Sceaux (1013
against 1451 at N = 3), pose errors within each other's noise, for 5-30 CPU s to make the pairs against 1-2 s for
retrieval alone. Before ``predict`` shrank large images by halvings (which moves the shipped model's boxes as a grey
level of noise does), Monstree at N = 3 registered 23 of 23 from pairs of recall 0.78: a pair or two decide it.

The boxes do not rank pairs that all overlap: on Sceaux, where every pair shares 3D points, the scores of all 55
pairs lie in 0.63-0.83 (Spearman 0.41 against the shared points of a 1024 px reconstruction), and the larger box of
a pair is anti-correlated with them (Spearman -0.71): large boxes are the network's prior where it sees little,
which this score reads as overlap.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from oetr.model import OETR
from oetr.model.inference import resize_long_side


def box_fraction(box: np.ndarray, size: tuple[int, int]) -> float:
    """Area of an xyxy ``box`` (pixels) over the area of its ``(W, H)`` image, in ``[0, 1]``."""
    w, h = size
    return float(max(box[2] - box[0], 0.0) * max(box[3] - box[1], 0.0) / (w * h))


def predicted_overlap(model: OETR, image0: np.ndarray, image1: np.ndarray, threads: int | None = 1) -> float:
    """The pair's predicted overlap (module docstring) from ``uint8`` ``(H, W, 3)`` BGR images."""
    boxes = model.predict(image0, image1, color="bgr", threads=threads)
    if not all(np.isfinite(boxes[k]).all() for k in ("box0", "box1")):
        return float("-inf")  # no boxes: never chosen
    size0, size1 = (image0.shape[1], image0.shape[0]), (image1.shape[1], image1.shape[0])
    return min(box_fraction(boxes["box0"], size0), box_fraction(boxes["box1"], size1))


def overlap_scores(
    model: OETR,
    read: Callable[[str], np.ndarray],
    names: Sequence[str],
    candidates: Sequence[tuple[str, str]],
    threads: int | None = 1,
) -> np.ndarray:
    """``(n, n)`` symmetric predicted overlaps of the ``candidates`` (pairs of ``names``), ``-inf`` elsewhere.

    ``read(name)`` gives a ``uint8`` ``(H, W, 3)`` BGR image; each image is read once and kept at the
    network's long side (area fractions do not depend on the scale), ``len(candidates)`` network calls.
    """
    index = {name: i for i, name in enumerate(names)}
    long_side = model.conf.long_side
    images: dict[str, np.ndarray] = {}

    def small(name: str) -> np.ndarray:
        if name not in images:
            image = read(name)
            images[name] = resize_long_side(image, long_side)[0] if max(image.shape[:2]) > long_side else image
        return images[name]

    scores = np.full((len(names), len(names)), -np.inf)
    for a, b in candidates:
        i, j = index[a], index[b]
        scores[i, j] = scores[j, i] = predicted_overlap(model, small(a), small(b), threads)
    return scores
