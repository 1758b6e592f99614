"""Mutual nearest-neighbour matching of SIFT descriptors: ours against OpenCV's brute-force matcher, side by side.

    python bench/nearest.py [--keypoints 1024 2048 4096 8192] [--long-side 1600] [--rounds 5]

For each keypoint budget, two images' RootSIFT descriptors (the ``sift`` matcher's, at most that many per image,
from two photographs of ``../shared/data`` at ``--long-side``, or two synthetic views) are matched by mutual
nearest neighbours with Lowe's ratio test 0.8, three ways, each giving the same matches (checked):

* ``ours``: :func:`oetr.matchers.nearest.l2_mutual_nearest_neighbours` (blocks, one BLAS thread, ``column_argmin``);
* ``opencv``: ``cv2.BFMatcher(cv2.NORM_L2).knnMatch(k=2)`` both ways, the ratio test and the mutual check, as a
  user of OpenCV writes it;
* ``numpy``: the whole distance matrix at once, its product on numpy's default BLAS threads
  (:func:`oetr.matchers.nearest.mutual_nearest_neighbours` on :func:`~oetr.matchers.nearest.l2_distances`).

Each is timed twice: alone (best of ``--rounds``, after 0.2 s idle), and followed by one SIFT detection on a
640 x 480 image (median), as matching is followed in ``oetr match`` and ``oetr evaluate``: a BLAS that keeps its
threads spinning after a product slows what comes next. Ratios are to ``opencv``.
"""

from __future__ import annotations

import argparse
import time
from functools import partial
from pathlib import Path

import cv2
import numpy as np

from oetr.matchers import make_matcher
from oetr.matchers.nearest import l2_distances, l2_mutual_nearest_neighbours, mutual_nearest_neighbours

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
RATIO = 0.8


def two_images(long_side: int) -> tuple[np.ndarray, np.ndarray, str]:
    """Two RGB photographs of the same scene at ``long_side`` px, or two synthetic textures."""
    photos = sorted((SHARED_DATA / "sceaux_castle" / "images").glob("*.jpg"))[:2]
    if len(photos) == 2:
        images = []
        for path in photos:
            image = cv2.imread(str(path))[:, :, ::-1]
            scale = long_side / max(image.shape[:2])
            images.append(np.ascontiguousarray(cv2.resize(image, None, fx=scale, fy=scale)))
        return images[0], images[1], "sceaux_castle"
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur((rng.random((960, 1280)) * 255).astype(np.uint8), (0, 0), 1.5)
    views = [cv2.resize(texture[y : y + 720, x : x + 960], (640, 480)) for x, y in ((0, 0), (160, 120))]
    return *(np.repeat(v[..., None], 3, axis=2) for v in views), "synthetic texture"


def opencv_mutual(d0: np.ndarray, d1: np.ndarray) -> np.ndarray:
    """``(K, 2)`` mutual nearest neighbours passing the ratio test in image 0's row, by OpenCV's BFMatcher."""
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    forward, backward = matcher.knnMatch(d0, d1, k=2), matcher.knnMatch(d1, d0, k=1)
    nn10 = np.array([m[0].trainIdx for m in backward])
    pairs = [(a.queryIdx, a.trainIdx) for a, b in forward if a.distance < RATIO * b.distance]
    return np.array([p for p in pairs if nn10[p[1]] == p[0]], np.int64).reshape(-1, 2)


def _ours(d0: np.ndarray, d1: np.ndarray) -> np.ndarray:
    return l2_mutual_nearest_neighbours(d0, d1, RATIO)[0]


def _numpy(d0: np.ndarray, d1: np.ndarray) -> np.ndarray:
    return mutual_nearest_neighbours(l2_distances(d0, d1), RATIO)[0]


def timed(fn, rounds: int, then=None) -> tuple[float, float]:
    """Best time of ``fn`` alone, and the median of ``fn`` followed by ``then`` (seconds)."""
    alone, followed = [], []
    for _ in range(rounds):
        time.sleep(0.2)
        start = time.perf_counter()
        fn()
        alone.append(time.perf_counter() - start)
        time.sleep(0.2)
        start = time.perf_counter()
        fn()
        then()
        followed.append(time.perf_counter() - start)
    return min(alone), float(np.median(followed))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--keypoints", type=int, nargs="+", default=[1024, 2048, 4096, 8192])
    parser.add_argument("--long-side", type=int, default=1600, help="px of the photographs (8192 keypoints fit)")
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    image0, image1, name = two_images(args.long_side)
    sift = cv2.SIFT_create(nfeatures=2048)
    grey = cv2.resize(cv2.cvtColor(image0, cv2.COLOR_RGB2GRAY), (640, 480))

    def detect() -> None:
        sift.detectAndCompute(grey, None)

    print(f"{name}: mutual nearest neighbours + ratio test {RATIO}; ms alone (best) / followed by a detection (median)")
    print(f"{'keypoints':>9s} {'matches':>7s} {'opencv':>15s} {'ours':>15s} {'numpy':>15s}   ours/opencv  numpy/opencv")
    for budget in args.keypoints:
        extractor = make_matcher("sift", max_keypoints=budget).extractor
        d0, d1 = extractor(image0).descriptors, extractor(image1).descriptors
        ways = {
            "opencv": partial(opencv_mutual, d0, d1),
            "ours": partial(_ours, d0, d1),
            "numpy": partial(_numpy, d0, d1),
        }
        found = {way: fn() for way, fn in ways.items()}
        for way, matches in found.items():
            if not np.array_equal(matches, found["opencv"]):
                raise SystemExit(f"{way} found other matches than OpenCV at {budget} keypoints")
        times = {way: timed(fn, args.rounds, detect) for way, fn in ways.items()}
        cells = " ".join(f"{1e3 * a:6.1f} / {1e3 * f:6.1f}" for a, f in times.values())
        ratios = [
            f"{times[w][0] / times['opencv'][0]:.2f}/{times[w][1] / times['opencv'][1]:.2f}" for w in ("ours", "numpy")
        ]
        print(f"{min(len(d0), len(d1)):9d} {len(found['opencv']):7d} {cells}   {ratios[0]:>11s}  {ratios[1]:>12s}")


if __name__ == "__main__":
    main()
