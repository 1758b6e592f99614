"""Pair scoring: ours (grid samples, cached depth) vs the naive per-pair full-resolution loop.

The naive loop is the official OETR code's approach: for every pair, read both depth maps and
reproject every valid pixel at full resolution, in both directions. Both sides here use the same
visibility test, so the box IoU between them measures what the sampling grid costs in accuracy.
Then a full scene build, with the time per stage (reading depth, scoring, images, writing).

With ``--executors``: the same build of several scenes of MegaDepth's size (1600 px, 1600 x 1067 depth
maps; 48 views, so that 800 candidates are scored and 200 pairs kept per scene, as the defaults do) run as
users run it, by the local process pool (``--workers``) and by ``--executor ray`` on a local Ray instance with
as many CPUs, side by side, alternating, with the ratio Ray / local: of the best builds, and per round (each
Ray build against the same round's local one). Ray once with its start-up (what one
``datagen build --executor ray`` costs on a laptop) and once on an instance already running (a cluster).
With fewer scenes than ``--workers`` (``--scenes 1``), only chunked scoring keeps every worker busy.
With ``--data``, the first ``--scenes`` scenes of that dataset are built.

    python bench/build_speed.py [--long-side 960] [--views 10] [--pairs 30]
    python bench/build_speed.py --executors [--scenes 4] [--views 48] [--long-side 1600] [--workers 2] [--rounds 2]
"""

from __future__ import annotations

import argparse
import filecmp
import json
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from datagen.build.run import BuildSettings, run_build
from datagen.sources import open_source
from datagen.synth.generate import SynthSettings, write_synthetic
from datagen.training_pairs.overlap import PairScorer, dense_overlap
from oetr.geometry.boxes import box_iou
from oetr.geometry.visibility import sample_depth


def naive_scores(views, pairs, rel_tol):
    """Per pair: read both depth maps, score every pixel (stride 1)."""
    out = []
    for i, j in pairs:
        d0, d1 = views[i].load_depth(), views[j].load_depth()
        s0, s1 = sample_depth(d0, views[i].camera, 1), sample_depth(d1, views[j].camera, 1)
        out.append(dense_overlap(views[i], views[j], s0, s1, d0, d1, rel_tol))
    return out


def timed_build(config: BuildSettings, out: Path, **options) -> float:
    shutil.rmtree(out, ignore_errors=True)
    start = time.perf_counter()
    run_build(config, out, progress=False, **options)
    return time.perf_counter() - start


def compare_executors(args) -> None:
    """Local pool vs Ray on the same scenes, same machine, same number of CPUs."""
    import ray

    with tempfile.TemporaryDirectory(dir="/tmp", prefix="bs") as tmp:  # short: Ray's socket paths
        tmp = Path(tmp)
        root = args.data or tmp / "scenes"
        if args.data is None:
            print(f"rendering {args.scenes} scenes x {args.views} views, long side {args.long_side} ...")
            # One colour ray per pixel: the images' quality does not matter here, and rendering is the slow part.
            synth = SynthSettings(
                scenes=args.scenes, views=args.views, long_side=args.long_side, seed=11, supersample=1
            )
            write_synthetic(root, synth, progress=False, workers=args.workers)
        scenes = sorted(open_source("synthetic", root).scene_ids())[: args.scenes]
        config = BuildSettings("synthetic", str(root), scenes=scenes, val_scenes=[])
        times: dict[str, list[float]] = {"local": [], "ray, with start-up": [], "ray, running instance": []}
        for _ in range(args.rounds):
            times["local"].append(timed_build(config, tmp / "local", workers=args.workers))
            times["ray, with start-up"].append(timed_build(config, tmp / "ray", workers=args.workers, executor="ray"))
            ray.init(num_cpus=args.workers, include_dashboard=False, _temp_dir=str(tmp / "r"), logging_level="ERROR")
            try:
                times["ray, running instance"].append(timed_build(config, tmp / "ray-warm", executor="ray"))
            finally:
                ray.shutdown()
        same = all(
            filecmp.cmp(tmp / "local" / f, tmp / other / f, shallow=False)
            for other in ("ray", "ray-warm")
            for f in [Path("pairs.jsonl"), *(p.relative_to(tmp / "local") for p in (tmp / "local").rglob("*.tar"))]
        )
        manifest = json.loads((tmp / "local" / "manifest.json").read_text())
        scored = sum(s["scored"] for s in manifest["scenes"].values())
        views = "/".join(sorted({str(s["views"]) for s in manifest["scenes"].values()}))
    local = min(times["local"])
    print(f"\n{len(scenes)} scenes x {views} views, long side {args.long_side}: {scored} pairs scored, "
          f"{manifest['pairs']} written; {args.workers} CPUs each; best of {args.rounds} (range)")  # fmt: skip
    for name, seconds in times.items():
        best = min(seconds)
        print(f"  {name:22s} {best:7.1f} s ({best:.1f}-{max(seconds):.1f})  ({scored / best:5.1f} pairs scored/s)  "
              f"ratio to local {best / local:.2f}")  # fmt: skip
    for name in ("ray, with start-up", "ray, running instance"):  # side by side: the same round's local build
        ratios = [a / b for a, b in zip(times[name], times["local"], strict=True)]
        print(f"  {name + ' / local, per round':41s} {min(ratios):.2f}-{max(ratios):.2f} (median "
              f"{statistics.median(ratios):.2f})")  # fmt: skip
    print(f"  output byte-identical: {same}; load average (1, 5, 15 min) at the end: {os.getloadavg()}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--executors", action="store_true", help="compare the local pool with Ray (see above)")
    parser.add_argument("--long-side", type=int, help="image long side (default 960; 1600 with --executors)")
    parser.add_argument("--views", type=int, help="views per scene (default 10; 48 with --executors)")
    parser.add_argument("--pairs", type=int, default=30, help="pairs scored by both methods")
    parser.add_argument("--scenes", type=int, default=4, help="with --executors: scenes built")
    parser.add_argument("--workers", type=int, default=2, help="with --executors: CPUs of each executor")
    parser.add_argument("--rounds", type=int, default=2, help="with --executors: builds of each, alternating")
    parser.add_argument("--data", type=Path, help="an existing synthetic dataset to use instead of rendering one")
    args = parser.parse_args()
    if args.executors:
        args.long_side, args.views = args.long_side or 1600, args.views or 48
        compare_executors(args)
        return
    args.long_side, args.views = args.long_side or 960, args.views or 10

    with tempfile.TemporaryDirectory() as tmp:
        root = args.data or Path(tmp) / "synthetic"
        if args.data is None:
            print(f"rendering 1 scene x {args.views} views, long side {args.long_side} ...")
            write_synthetic(
                root, SynthSettings(scenes=1, views=args.views, long_side=args.long_side, seed=3), progress=False
            )
        source = open_source("synthetic", root)
        scene = source.load_scene(source.scene_ids()[0])
        pairs, _ = scene.covisibility()
        pairs = [tuple(p) for p in pairs[: args.pairs].tolist()]
        rel_tol = BuildSettings("synthetic", str(root)).depth_tolerance

        start = time.perf_counter()
        naive = naive_scores(scene.views, pairs, rel_tol)
        t_naive = time.perf_counter() - start
        start = time.perf_counter()
        scorer = PairScorer(scene.views, rel_tol=rel_tol)
        ours = [scorer.score(i, j) for i, j in pairs]
        t_ours = time.perf_counter() - start

        ious, gaps = [], []
        for a, b in zip(naive, ours, strict=True):
            for box_a, box_b in ((a.box0, b.box0), (a.box1, b.box1)):
                if box_a is not None and box_b is not None:
                    ious.append(float(box_iou(box_a, box_b)))
            gaps += [abs(a.overlap0 - b.overlap0), abs(a.overlap1 - b.overlap1)]
        w, h = scene.views[0].camera.size
        print(f"\npair scoring, {len(pairs)} pairs, images ~{w}x{h}, stride {scorer.stride_of(0)} (ours) vs 1 (naive)")
        print(f"  naive per-pair full resolution: {t_naive:8.3f} s  ({1000 * t_naive / len(pairs):7.1f} ms/pair)")
        print(f"  ours (grid, cached depth):      {t_ours:8.3f} s  ({1000 * t_ours / len(pairs):7.1f} ms/pair)")
        print(
            f"  speed-up: {t_naive / t_ours:.1f}x   box IoU ours vs naive: mean {np.mean(ious):.4f}, "
            f"min {np.min(ious):.4f}   overlap gap: max {np.max(gaps):.4f}"
        )

        out = Path(tmp) / "build"
        start = time.perf_counter()
        manifest = run_build(
            BuildSettings("synthetic", str(root), pairs_per_scene=0, val_scenes=[]), out, progress=False
        )
        total = time.perf_counter() - start
        seconds = next(iter(manifest["scenes"].values()))["seconds"]
        print(f"\nfull scene build: {manifest['pairs']} pairs written in {total:.2f} s")
        for stage, s in sorted(seconds.items(), key=lambda kv: -kv[1]):
            print(f"  {stage:14s} {s:7.3f} s  {100 * s / total:5.1f} %")


if __name__ == "__main__":
    main()
