"""What the match cache saves: the same evaluation run twice side by side in one process, then once more
with one more overlap mode.

    python bench/evaluate_cache.py [--shards SPEC [--split val]] [--max-pairs N] [--matcher sift]

Pairs: ``--shards`` (a datagen build folder or shard pattern), else Strecha's consecutive views from
../shared/data (a SuperGlue pairs file). Run 1 matches ``none`` and ``model`` (the shipped network)
into an empty cache; run 2 repeats it, every match and pose estimate read from the cache, only the errors
and metrics recomputed; run 3 adds ``matches``, the first-pass baseline, and matches that mode only. Printed: each
run's seconds, runs 2 and 3 as a fraction of run 1, the cache hits and misses, and whether run 2's
figures equal run 1's (timings aside).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

from oetr.eval.cache import MatchCache
from oetr.eval.inputs import open_pairs_file, open_shards
from oetr.eval.runner import EvaluationSettings, run_evaluation
from oetr.eval.strecha import write_pairs_file
from oetr.matchers import make_matcher
from oetr.model import OETR

SHARED_DATA = Path(os.environ.get("OETR_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--shards", help="a datagen build folder or shard pattern (default: Strecha from shared data)")
    parser.add_argument("--split", default="val")
    parser.add_argument("--max-pairs", type=int)
    parser.add_argument("--matcher", default="sift")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if args.shards is not None:
            open_input, name = (lambda: open_shards(args.shards, args.split)), args.shards
        elif (SHARED_DATA / "strecha").is_dir():
            pairs = write_pairs_file(SHARED_DATA / "strecha", tmp / "strecha_pairs.txt")
            open_input, name = (lambda: open_pairs_file(pairs, SHARED_DATA / "strecha")), "strecha"
        else:
            print(f"no --shards and {SHARED_DATA / 'strecha'} is absent: nothing to evaluate")
            return
        model, matcher, settings = OETR.pretrained(), make_matcher(args.matcher), EvaluationSettings()

        def run(out: str, modes: tuple[str, ...]) -> tuple[dict, float, MatchCache]:
            cache = MatchCache(tmp / "cache")
            start = time.perf_counter()
            report = run_evaluation(
                open_input(),
                matcher,
                modes,
                tmp / out,
                settings,
                model=model,
                max_pairs=args.max_pairs,
                match_pictures=0,
                progress=False,
                cache=cache,
            )
            return report, time.perf_counter() - start, cache

        first, t1, c1 = run("first", ("none", "model"))
        second, t2, c2 = run("second", ("none", "model"))
        _, t3, c3 = run("third", ("none", "model", "matches"))

    def figures(report: dict) -> str:
        modes = {m: {k: v for k, v in s.items() if k != "seconds_per_pair"} for m, s in report["modes"].items()}
        return json.dumps(modes, sort_keys=True)

    print(f"{name}: {first['pairs']} pairs, {args.matcher}, long side {settings.long_side}")
    for label, seconds, cache in (("none,model", t1, c1), ("none,model again", t2, c2), ("+ matches", t3, c3)):
        share = f"= {seconds / t1:.3f} of run 1" if cache is not c1 else " " * 17
        poses = f"poses {cache.poses.hits} hits / {cache.poses.misses} misses"
        print(f"{label:18s} {seconds:7.2f} s  {share}   matches {cache.hits} hits / {cache.misses} misses, {poses}")
    print(f"run 2's figures equal run 1's (timings aside): {figures(first) == figures(second)}")


if __name__ == "__main__":
    main()
