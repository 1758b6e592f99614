"""SIFT on a large generated pair, side by side in one run: the whole image at native resolution, in
tiles (:class:`oetr.matchers.tiled.TiledExtractor`), and resized to ``--long-side``.

    python bench/tiles.py [--width 6000 --height 4000] [--sigmas 1 4 16] [--max-keypoints 8192]
        [--tile-size 2048] [--overlap 256] [--long-side 1024] [--threads 1]

The pair: band-passed noise with detail at ``--sigmas`` (pixels; 1 is finer than a 6x resize keeps),
and that image warped by a known homography (2 degree rotation, scale 1.03, a shift). Each case runs
in a fresh process, which loads the two uint8 RGB images, extracts both (timed) and matches them
(mutual nearest neighbours, ratio 0.8). Peak RSS is the process's high-water mark after extraction,
with what the loaded images alone took beside it. A match is correct when its image-0 keypoint,
mapped by the homography, lands within 1 native pixel of its image-1 keypoint; errors are at native
resolution for every case (resized keypoints scaled back).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from oetr.matchers import SIFT, Features, NearestNeighbour
from oetr.matchers.tiled import TiledExtractor

CASES = ("whole", "tiled", "resized")
ANGLE, SCALE, SHIFT = np.deg2rad(2.0), 1.03, (17.3, -11.6)
HOMOGRAPHY = np.array(  # image 0 -> image 1, COLMAP pixel coordinates
    [
        [SCALE * np.cos(ANGLE), -SCALE * np.sin(ANGLE), SHIFT[0]],
        [SCALE * np.sin(ANGLE), SCALE * np.cos(ANGLE), SHIFT[1]],
        [0, 0, 1],
    ]
)


def make_pair(width: int, height: int, sigmas: list[float], seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Two RGB uint8 ``(height, width, 3)`` images: noise band-passed as ``sum G(s) - G(3 s)`` over
    ``sigmas``, and its warp by :data:`HOMOGRAPHY`."""
    noise = np.random.default_rng(seed).standard_normal((height, width)).astype(np.float32)
    gray = sum(cv2.GaussianBlur(noise, (0, 0), s) - cv2.GaussianBlur(noise, (0, 0), 3 * s) for s in sigmas)
    del noise
    gray = np.clip(128 + gray * (60 / gray.std()), 0, 255).astype(np.uint8)
    half = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1]])  # COLMAP = OpenCV + 0.5
    warped = cv2.warpPerspective(gray, np.linalg.inv(half) @ HOMOGRAPHY @ half, (width, height), flags=cv2.INTER_CUBIC)
    return np.repeat(gray[..., None], 3, axis=2), np.repeat(warped[..., None], 3, axis=2)


def _peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # Linux: KiB


def run_case(case: str, folder: Path, args: argparse.Namespace) -> dict:
    """One case on the pair saved in ``folder``: times, peak RSS, matches and their native errors."""
    cv2.setNumThreads(args.threads)
    images = [np.load(folder / f"image{i}.npy") for i in (0, 1)]
    loaded_gb = _peak_rss_gb()
    sift = SIFT(args.max_keypoints)
    factor = 1.0
    if case == "resized":
        factor = max(images[0].shape[:2]) / args.long_side
        size = (round(images[0].shape[1] / factor), round(images[0].shape[0] / factor))
        images = [cv2.resize(i, size, interpolation=cv2.INTER_AREA) for i in images]
    extractor = TiledExtractor(sift, args.tile_size, args.overlap) if case == "tiled" else sift
    start = time.perf_counter()
    features = [extractor(i) for i in images]
    seconds = time.perf_counter() - start
    peak_gb = _peak_rss_gb()
    scaled = [Features(f.keypoints * factor, f.descriptors, f.scores) for f in features]  # COLMAP: corners scale
    matches = np.zeros((0, 2), np.int64)
    if all(len(f.keypoints) > 1 for f in scaled):
        matches, _ = NearestNeighbour("l2", 0.8)(*scaled, None, None)
    p0 = np.c_[scaled[0].keypoints[matches[:, 0]], np.ones(len(matches))] @ HOMOGRAPHY.T
    errors = np.linalg.norm(p0[:, :2] / p0[:, 2:] - scaled[1].keypoints[matches[:, 1]], axis=1)
    correct = errors < 1.0
    return {
        "case": case,
        "seconds": seconds,
        "peak_gb": peak_gb,
        "images_gb": loaded_gb,
        "keypoints": int(np.mean([len(f.keypoints) for f in features])),
        "matches": len(matches),
        "correct": int(correct.sum()),
        "median_error": float(np.median(errors[correct])) if correct.any() else float("nan"),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--width", type=int, default=6000)
    parser.add_argument("--height", type=int, default=4000)
    parser.add_argument("--sigmas", type=float, nargs="+", default=[1.0, 4.0, 16.0])
    parser.add_argument("--max-keypoints", type=int, default=8192)
    parser.add_argument("--tile-size", type=int, default=2048)
    parser.add_argument("--overlap", type=int, default=256)
    parser.add_argument("--long-side", type=int, default=1024)
    parser.add_argument("--threads", type=int, default=1, help="OpenCV threads in each case")
    parser.add_argument("--cases", nargs="+", choices=CASES, default=list(CASES))
    parser.add_argument("--case", choices=CASES, help=argparse.SUPPRESS)  # one case, in a child process
    parser.add_argument("--folder", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.case:
        print(json.dumps(run_case(args.case, args.folder, args)))
        return

    with tempfile.TemporaryDirectory() as tmp:
        for i, image in enumerate(make_pair(args.width, args.height, args.sigmas)):
            np.save(Path(tmp) / f"image{i}.npy", image)
        rows = []
        for case in args.cases:
            child = subprocess.run(
                [sys.executable, __file__, *sys.argv[1:], "--case", case, "--folder", tmp],
                capture_output=True,
                text=True,
            )
            if child.returncode:
                sys.exit(f"case {case} failed:\n{child.stderr}")
            rows.append(json.loads(child.stdout.strip().splitlines()[-1]))
    megapixels = args.width * args.height / 1e6
    print(
        f"SIFT, {args.width} x {args.height} ({megapixels:.1f} MP) pair, detail at sigmas {args.sigmas} px, "
        f"{args.max_keypoints} keypoints, tiles {args.tile_size}/{args.overlap}, resized to {args.long_side}, "
        f"{args.threads} OpenCV thread(s); times and RSS for extracting both images"
    )
    base = rows[0]
    header = ("case", "extract s", "x base", "peak RSS GB", "x base", "images GB", "kpts", "matches", "correct")
    print(("{:>9} " * len(header)).format(*header) + "  median err px (correct, native)")
    for r in rows:
        print(
            f"{r['case']:>9} {r['seconds']:9.1f} {r['seconds'] / base['seconds']:9.2f} {r['peak_gb']:9.2f} "
            f"{r['peak_gb'] / base['peak_gb']:9.2f} {r['images_gb']:9.2f} {r['keypoints']:9d} {r['matches']:9d} "
            f"{r['correct']:9d}  {r['correct'] / max(r['matches'], 1):5.1%}, {r['median_error']:.3f}"
        )


if __name__ == "__main__":
    main()
