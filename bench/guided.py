"""Time guided vs plain matching per pair, side by side in one run, for SIFT and DISK+LightGlue.

    python bench/guided.py [--pairs 6] [--long-side 640] [--repeats 3] [--matchers sift disk+lightglue]
        [--model shipped|CKPT] [--model-threads 1 2]

With ``--model``, also what model-guided matching costs as ``oetr evaluate --overlap model`` and
``oetr match`` run it against plain matching: the default, checked guidance (plain matching first,
the network's prediction and the crops only where plain matching verifies too few inliers, the
better verified result kept; the crop that keeps plain's resolution matched on plain's keypoints,
:mod:`oetr.guidance.plain_reuse`), the same check detecting every crop again (``detect``, as before that
module), and ``--guidance always`` (prediction *plus* the crops for every pair), with the paths the check
took; for each torch thread count of ``--model-threads``, on an idle machine and on a busy one (another
process keeping one core busy, as a second job or a data loader would): the thread setting ``oetr evaluate``
uses is chosen from this table.

Pairs: views of freshly rendered synthetic scenes (in a temporary folder) and, when present, the
real MegaDepth pair of ``../shared/data/megadepth_sample``; ground-truth boxes come from depth
reprojection (``datagen.training_pairs.overlap``, as in the shards). A pair's time is the best of ``--repeats``
runs of :func:`oetr.guidance.matching.match_pair` (crop, resize, extract, match, map back; not image
loading), after one warm-up run per matcher. The pose error of each result is printed beside its
time, so that speed is never read alone.
"""

from __future__ import annotations

import argparse
import itertools
import logging
import multiprocessing as mp
import os
import tempfile
import time
from collections import Counter
from contextlib import contextmanager
from functools import partial
from pathlib import Path

import numpy as np

from datagen.sources import open_source
from datagen.training_pairs.overlap import PairScorer
from oetr.eval.metrics import evaluate_pair
from oetr.eval.pair_stream import Pair
from oetr.eval.runner import EvaluationSettings
from oetr.geometry.boxes import scale_ratio
from oetr.geometry.cameras import PairGeometry
from oetr.guidance.check import GuidanceCheck
from oetr.guidance.guide import guide_pair
from oetr.guidance.modes import GT, MODEL, NONE
from oetr.matchers import make_matcher
from oetr.model import OETR

SHARED_DATA = Path(os.environ.get("OETR_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


def make_pair(name: str, scorer: PairScorer, i: int, j: int, min_box_share: float = 0.02) -> Pair | None:
    """Views ``i`` and ``j`` of a scene with their ground-truth boxes, or ``None`` when either box
    covers less than ``min_box_share`` of its image."""
    overlap = scorer.score(i, j)
    v0, v1 = scorer.views[i], scorer.views[j]
    if overlap.box0 is None or overlap.box1 is None:
        return None
    for box, view in ((overlap.box0, v0), (overlap.box1, v1)):
        if (box[2] - box[0]) * (box[3] - box[1]) < min_box_share * view.camera.width * view.camera.height:
            return None
    geometry = PairGeometry.from_views(v0.camera, v0.cam_from_world, v1.camera, v1.cam_from_world)
    images = v0.load_image(), v1.load_image()
    return Pair(name, v0.name, v1.name, *images, geometry, overlap.box0, overlap.box1)


def synthetic_pairs(root: Path, count: int) -> list[Pair]:
    source = open_source("synthetic", root, scenes=2, views=8, seed=0, long_side=640, points_per_view=100)
    pairs = []
    for scene_id in source.scene_ids():
        scorer = PairScorer(source.load_scene(scene_id).views)
        for i, j in itertools.combinations(range(len(scorer.views)), 2):
            name = f"{Path(scorer.views[i].name).stem}-{Path(scorer.views[j].name).stem}"
            pair = make_pair(name, scorer, i, j)
            if pair is not None:
                pairs.append(pair)
    # The widest spread of scale ratios among the usable pairs.
    pairs.sort(key=lambda p: float(scale_ratio(p.box0, p.box1)))
    picks = np.unique(np.linspace(0, len(pairs) - 1, min(count, len(pairs))).round().astype(int))
    return [pairs[i] for i in picks]


def megadepth_pair(root: Path) -> Pair | None:
    if not (root / "sample.npz").is_file():
        return None
    scene = open_source("megadepth", root, scene_info=root / "sample.npz", trust_pickle=True).load_scene("sample")
    names = [v.name for v in scene.views]
    i, j = names.index("5122787062_7ef463a806_o.jpg"), names.index("8583256543_96562c14f2_o.jpg")
    return make_pair("megadepth_sample", PairScorer(scene.views), i, j)


def best_time(fn, repeats: int):
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - start)
    return min(times), result


def bench(matcher_name: str, pairs: list[Pair], long_side: int, max_keypoints: int, repeats: int) -> None:
    matcher = make_matcher(matcher_name, max_keypoints=max_keypoints)
    settings = EvaluationSettings(long_side=long_side)
    guide_pair(matcher, pairs[0].image0, pairs[0].image1, NONE, None, settings)  # warm-up
    print(f"\n{matcher_name} (long side {long_side}, {max_keypoints} keypoints, best of {repeats})")
    header = f"{'pair':34s} {'scale':>5s} {'plain s':>8s} {'guided s':>8s} {'ratio':>6s}"
    print(f"{header}  matches p/g   error p/g (deg)  path")
    totals = np.zeros(2)
    for pair in pairs:
        row = []
        for mode in (NONE, GT):
            run = partial(
                guide_pair, matcher, pair.image0, pair.image1, mode, lambda p=pair: (p.box0, p.box1), settings
            )
            seconds, (result, _) = best_time(run, repeats)
            m = result.matches
            metrics = evaluate_pair(m.mkpts0, m.mkpts1, pair.geometry, len(m.kpts0), len(m.kpts1))
            row.append((seconds, len(m), metrics.error_pose, result.path))
        (tp, np_, ep, _), (tg, ng, eg, path) = row
        totals += (tp, tg)
        ratio = float(scale_ratio(pair.box0, pair.box1))
        print(
            f"{pair.key:34s} {ratio:5.2f} {tp:8.3f} {tg:8.3f} {tg / tp:6.2f}  {np_:5d}/{ng:<5d}  "
            f"{ep:7.2f}/{eg:<7.2f}  {path}"
        )
    print(f"{'total':34s} {'':5s} {totals[0]:8.3f} {totals[1]:8.3f} {totals[1] / totals[0]:6.2f}")


def _spin() -> None:
    while True:
        pass


@contextmanager
def busy_core(busy: bool):
    """Keep one core busy with another process for the duration of the block (when ``busy``)."""
    if not busy:
        yield
        return
    process = mp.get_context("spawn").Process(target=_spin, daemon=True)
    process.start()
    time.sleep(0.5)
    try:
        yield
    finally:
        process.terminate()
        process.join()


def bench_model(model: OETR, matcher_name: str, pairs: list[Pair], long_side: int, max_keypoints: int,
                repeats: int, threads: list[int]) -> None:  # fmt: skip
    """Plain matching vs model-guided matching as users run it, per thread count, idle and busy: the
    default, checked guidance (:func:`oetr.guidance.check.checked_match`: plain first, the network
    and the crops only where plain matching verifies fewer than ``plain_enough`` inliers), the same check
    detecting every crop again, and ``--guidance always`` (prediction + crops for every pair), each one
    :func:`oetr.guidance.guide.guide_pair`."""
    matcher = make_matcher(matcher_name, max_keypoints=max_keypoints)
    checked_settings = EvaluationSettings(long_side=long_side)  # the default check
    policies = {  # what is timed against plain matching
        "checked": checked_settings,
        "detect": EvaluationSettings(long_side=long_side, check=GuidanceCheck(reuse_plain=False)),
        "always": EvaluationSettings(long_side=long_side, check=None),
    }
    guide_pair(matcher, pairs[0].image0, pairs[0].image1, NONE, None, checked_settings)  # warm-up
    print(f"\n{matcher_name}: plain vs model-guided matching, seconds over {len(pairs)} pairs (ratios to plain)")
    columns = "".join(f" {name:>8s} {'ratio':>6s}" for name in policies)
    print(f"{'load':6s} {'threads':>7s} {'plain':>8s}{columns}  paths (checked)")
    for busy in (False, True):
        with busy_core(busy):
            for n in threads:
                totals, paths = Counter(), Counter()
                for pair in pairs:
                    images = (pair.image0, pair.image1)
                    seconds, _ = best_time(partial(guide_pair, matcher, *images, NONE, None, checked_settings), repeats)
                    totals["plain"] += seconds

                    def predict(pair=pair, n=n):
                        boxes = model.predict(pair.image0, pair.image1, threads=n)
                        return boxes["box0"], boxes["box1"]

                    for name, settings in policies.items():
                        seconds, (result, _) = best_time(
                            partial(guide_pair, matcher, *images, MODEL, predict, settings), repeats
                        )
                        totals[name] += seconds
                        paths[result.path] += name == "checked"
                taken = ", ".join(f"{path} {count}" for path, count in paths.most_common() if count)
                ratios = "".join(f" {totals[name]:8.3f} {totals[name] / totals['plain']:6.2f}" for name in policies)
                print(f"{'busy' if busy else 'idle':6s} {n:7d} {totals['plain']:8.3f}{ratios}  {taken}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pairs", type=int, default=6, help="synthetic pairs")
    parser.add_argument("--long-side", type=int, default=640, help="plain matching's long side, the crops' limit")
    parser.add_argument("--max-keypoints", type=int, default=2048)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--matchers", nargs="+", default=["sift", "disk+lightglue"])
    parser.add_argument("--model", help="also time model-guided matching: 'shipped' or a checkpoint")
    parser.add_argument("--model-threads", nargs="+", type=int, default=[1, 2], help="torch threads to compare")
    args = parser.parse_args()
    logging.getLogger("datagen").setLevel(logging.ERROR)  # the sample's scene_info lists 1763 absent images
    with tempfile.TemporaryDirectory() as tmp:
        pairs = synthetic_pairs(Path(tmp), args.pairs)
    real = megadepth_pair(SHARED_DATA / "megadepth_sample")
    pairs += [real] if real is not None else []
    for name in args.matchers:
        bench(name, pairs, args.long_side, args.max_keypoints, args.repeats)
    if args.model:
        model = OETR.pretrained() if args.model == "shipped" else OETR.from_checkpoint(args.model)
        for name in args.matchers:
            bench_model(model, name, pairs, args.long_side, args.max_keypoints, args.repeats, args.model_threads)


if __name__ == "__main__":
    main()
