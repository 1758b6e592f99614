"""Relative-pose accuracy of plain vs overlap-guided matching on the real pose benchmarks of ../shared/data,
per pose estimator at the best threshold of a sweep (as glue-factory reports it).

    python bench/poses.py [--matcher sift] [--checkpoint CKPT] [--long-side 640]
        [--estimator ransac,magsac,poselib] [--sweep 0.5,1,1.5,2,2.5,3] [--out bench_out/poses]

Sets: Strecha's fountain-P11 and Herz-Jesus-P8 (laser-scan-grade cameras; every pair of consecutive
views, converted to a SuperGlue pairs file) and the ScanNet sample's pairs file. Each set is run
through :func:`oetr.eval.runner.run_evaluation` with the overlap modes ``none`` (whole images),
``model`` (the shipped ``lite`` network, or ``--checkpoint``) and ``matches`` (the first-pass
baseline), side by side on the same pairs. Printed per set and mode: AUC@5/10/20 and precision of
OpenCV's RANSAC at 1 px (the field's protocol), then each estimator's AUC@5/10/20 at its best threshold
of the sweep (pixels at the ``--long-side`` resolution) and that threshold. Each set's full report is
written under ``--out``, its matches cached in ``--out/cache`` (a re-run with other estimators does not
match again). Skipped when ../shared/data is absent.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from oetr.eval.cache import MatchCache
from oetr.eval.inputs import open_pairs_file
from oetr.eval.runner import EvaluationSettings, run_evaluation
from oetr.eval.strecha import write_pairs_file
from oetr.matchers import make_matcher
from oetr.model import OETR

SHARED_DATA = Path(os.environ.get("OETR_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
MODES = ("none", "model", "matches")
SWEEP = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0)  # px, glue-factory's list


def _list(cast):
    return lambda text: tuple(cast(v) for v in text.split(",") if v.strip())


def _aucs(summary: dict) -> str:
    return " / ".join(f"{100 * summary[f'auc@{t}']:5.1f}" for t in (5, 10, 20))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--matcher", default="sift")
    parser.add_argument("--checkpoint", type=Path, help="the network of --overlap model (default: the shipped one)")
    parser.add_argument("--long-side", type=int, default=640)
    parser.add_argument("--estimator", type=_list(str), default=("ransac", "magsac", "poselib"))
    parser.add_argument("--sweep", type=_list(float), default=SWEEP, help="thresholds in px (default glue-factory's)")
    parser.add_argument("--out", type=Path, default=Path("bench_out/poses"))
    args = parser.parse_args()
    if not SHARED_DATA.is_dir():
        print(f"{SHARED_DATA} is absent: nothing to evaluate")
        return
    model = OETR.from_checkpoint(args.checkpoint) if args.checkpoint else OETR.pretrained()
    matcher = make_matcher(args.matcher)
    strecha, scannet = SHARED_DATA / "strecha", SHARED_DATA / "scannet_sample"
    sets = {}
    if strecha.is_dir():
        sets["strecha"] = (write_pairs_file(strecha, args.out / "strecha_pairs.txt"), strecha)
    if (scannet / "pairs_with_gt.txt").is_file():
        sets["scannet"] = (scannet / "pairs_with_gt.txt", scannet / "images")
    for name in {"strecha", "scannet"} - set(sets):
        print(f"{name}: absent from {SHARED_DATA}, skipped")
    # The main table: the field's protocol (OpenCV RANSAC, 1 px) first, whatever else is asked for.
    estimators = tuple(dict.fromkeys(("ransac", *args.estimator)))
    settings = EvaluationSettings(long_side=args.long_side, estimators=estimators, threshold_sweep=args.sweep)
    cache = MatchCache(args.out / "cache")
    print(f"{args.matcher}, long side {args.long_side}; AUC@5 / @10 / @20 (%), precision (%), seconds per pair;")
    print(f"then per estimator: AUC@5 / @10 / @20 (%) at the best threshold of {', '.join(map(str, args.sweep))} px")
    for name, (pairs, images) in sets.items():
        report = run_evaluation(open_pairs_file(pairs, images), matcher, MODES, args.out / name, settings,
                                model=model, match_pictures=2, progress=False, cache=cache)  # fmt: skip
        for mode in MODES:
            s = report["modes"][mode]
            print(f"{name:8s} {report['pairs']:3d} pairs  {mode:8s} {_aucs(s)}   P {100 * s['precision']:5.1f}   "
                  f"{s['seconds_per_pair']:.3f} s", flush=True)  # fmt: skip
            for estimator in args.estimator:
                best = report["poses"][mode][estimator]
                print(f"{'':23s}{estimator:8s} {_aucs(best)}   at {best['best_threshold']:g} px")


if __name__ == "__main__":
    main()
