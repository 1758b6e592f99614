"""The checked guidance's gate (``--plain-enough``, ``min_gain``) swept offline on evaluated real sets, set by set.

    python bench/gate_sweep.py RUNS [--tag sift-640-checked0] [--plain-enough 0,50,100,200,400] [--min-gain 1,1.2,1.5]

``RUNS`` is a ``bench/real_sets.py --plain-enough 0`` output folder: with ``--plain-enough 0`` every pair's model
mode matched both the whole images and the crops, and its ``pairs.jsonl`` records both results' verified inliers
and grid cells (:mod:`oetr.guidance.check`) and the pose errors of the one kept. The decision of any other gate
follows from them without matching again: plain matching where plain verified at least ``plain_enough`` inliers,
where the boxes were degenerate or covered the images, or where the crops' verified cells were not more than
``min_gain`` times plain's; the crops' result otherwise (``min_gain`` below 1 would keep crops that the run did not,
whose poses it did not measure: not swept). Printed per set and gate: pose AUC@10 (%) with each estimator, and the
share of pairs whose crops are kept; then, per gate, the mean over sets, the worst set's AUC@10 against plain
matching, and how many pairs pay for the network. ``RUNS/gate_sweep.json`` holds the figures.
"""

from __future__ import annotations

import argparse
import json
import sys
from itertools import product
from pathlib import Path

import numpy as np

from oetr.eval.metrics import pose_auc

GUIDED_PATH = "guided"


def read_set(folder: Path, tag: str) -> list[tuple[dict, dict]] | None:
    """``[(none record, model record)]`` of a set's run ``tag`` (``None`` without one)."""
    path = folder / tag / "pairs.jsonl"
    if not path.is_file():
        return None
    records = [json.loads(line) for line in path.read_text().splitlines()]
    none = {r["key"]: r for r in records if r["mode"] == "none"}
    return [(none[r["key"]], r) for r in records if r["mode"] == "model" and r["key"] in none]


def decided(none: dict, model: dict, plain_enough: int, min_gain: float) -> tuple[dict, bool]:
    """The pose errors (per estimator and threshold) the gate keeps for one pair, and whether they are the crops'."""
    verified = model.get("verified") or {}
    plain, guided = verified.get("plain"), verified.get("guided")
    enough = plain_enough and plain is not None and plain["inliers"] >= plain_enough  # 0: never enough
    if plain is None or enough or guided is None or model["path"] != GUIDED_PATH:
        return none["pose_errors"], False
    if guided["cells"] > min_gain * plain["cells"]:
        return model["pose_errors"], True
    return none["pose_errors"], False


def auc10(errors: list[float]) -> float:
    return 100 * pose_auc(errors, (10,))[0]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path)
    parser.add_argument("--tag", default="sift-640-checked0", help="the run of each set (its folder name)")
    parser.add_argument("--plain-enough", default="50,100,200,400,0", help="0: always compare both results")
    parser.add_argument("--min-gain", default="1,1.2,1.5")
    args = parser.parse_args()
    sets = {f.name: read_set(f, args.tag) for f in sorted(args.runs.iterdir()) if f.is_dir()}
    sets = {name: pairs for name, pairs in sets.items() if pairs}
    gates = list(product([int(v) for v in args.plain_enough.split(",")], [float(v) for v in args.min_gain.split(",")]))
    estimators = sorted(next(iter(sets.values()))[0][0]["pose_errors"])
    results = {}
    for (plain_enough, min_gain), (name, pairs) in product(gates, sets.items()):
        kept = [decided(n, m, plain_enough, min_gain) for n, m in pairs]
        row = {"pairs": len(pairs), "crops": sum(c for _, c in kept) / len(pairs)}
        inliers = [m.get("verified", {}).get("plain", {}).get("inliers", 0) for _, m in pairs]
        row["tried"] = sum(not plain_enough or n < plain_enough for n in inliers)
        for estimator in estimators:
            threshold = next(iter(kept[0][0][estimator]))
            row[estimator] = auc10([errors[estimator][threshold] for errors, _ in kept])
            row[f"{estimator}_plain"] = auc10([n["pose_errors"][estimator][threshold] for n, _ in pairs])
        results[f"{plain_enough}/{min_gain:g}/{name}"] = row
    print(f"AUC@10 (%) per set and gate (plain_enough / min_gain); estimators {', '.join(estimators)}")
    print("| gate | " + " | ".join(sets) + " | mean | worst vs plain | pairs tried |")
    print("|---|" + "---|" * (len(sets) + 3))
    for plain_enough, min_gain in gates:
        rows = [results[f"{plain_enough}/{min_gain:g}/{name}"] for name in sets]
        per_set = [" / ".join(f"{r[e]:.1f}" for e in estimators) for r in rows]
        mean = " / ".join(f"{np.mean([r[e] for r in rows]):.2f}" for e in estimators)
        worst = " / ".join(f"{min(r[e] - r[e + '_plain'] for r in rows):+.1f}" for e in estimators)
        tried = sum(r["tried"] for r in rows)
        print(f"| {plain_enough} / {min_gain:g} | " + " | ".join(per_set) + f" | {mean} | {worst} | {tried} |")
    plain = [results[f"{gates[0][0]}/{gates[0][1]:g}/{name}"] for name in sets]
    per_set = [" / ".join(f"{r[e + '_plain']:.1f}" for e in estimators) for r in plain]
    mean = " / ".join(f"{np.mean([r[e + '_plain'] for r in plain]):.2f}" for e in estimators)
    print("| plain | " + " | ".join(per_set) + f" | {mean} | | |")
    (args.runs / "gate_sweep.json").write_text(json.dumps(results, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
