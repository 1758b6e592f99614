"""Which pairs are worth matching: ``oetr pairs`` by retrieval, by the network's predicted overlap and by name
order at the same N, against every pair, each image set on its own.

For each set (the Strecha scenes, Sceaux castle, Monstree under ``--data``; absent ones skipped): every pair is
matched and reconstructed first (the reference), then for each N of ``--n`` the pairs of ``--sequential N``,
``--retrieval N`` and ``--overlap-score N`` (its candidates: each image's 2N most similar by retrieval), each
matched with ``oetr match --overlap none --matcher sift --long-side 640`` and reconstructed with
``oetr reconstruct --threads 1`` (the commands as users run them, through ``oetr.cli.main.main``). Columns: pairs,
CPU seconds to make them (image decoding included), top-N recall (the share of each image's N partners sharing
the most 3D points in the reference model that the pairs hold), wall and CPU seconds of matching (CPU time is
the figure to compare on a shared machine), registered images, 3D points, and the median rotation
(degrees) and position (share of the scene extent) errors after a similarity alignment, against the
ground-truth cameras (Strecha) or against the reference model's poses (Sceaux, Monstree: no ground truth).
Sceaux is reconstructed with one SIMPLE_PINHOLE camera, Monstree with a SIMPLE_RADIAL camera per image (portrait
and landscape photos), Strecha with the default, as ``bench/real_sets.py`` does.

``--descriptors`` also prints, per set, the top-N recall of the global descriptors considered for
``--retrieval`` (:mod:`oetr.pair_selection.retrieval` explains the choice): XFeat cells averaged, XFeat VLAD
(the chosen one), EfficientNet-Lite0 (ImageNet) GeM-pooled, RootSIFT bag of words.

    python bench/pairs.py [--data ../shared/data] [--sets fountain-P11,Herz-Jesus-P8,sceaux,monstree]
        [--n 3,5] [--long-side 640] [--descriptors] [--out bench_out/pairs]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap: the other order breaks cv2's PNG writing)
import numpy as np
import torch
from descriptors import CANDIDATES
from reconstruct import ground_truth, load_result

from oetr.cli.main import main as oetr
from oetr.data.colmap_model import read_colmap_model
from oetr.hloc.pair_lists import folder_images, read_pairs, top_pairs
from oetr.pair_selection.covisibility import shared_points
from oetr.sfm import pose_accuracy

SETS = {  # name: (images folder under --data, ground-truth scene folder or None, reconstruct flags)
    "fountain-P11": ("strecha/fountain-P11/images", "strecha/fountain-P11", []),
    "Herz-Jesus-P8": ("strecha/Herz-Jesus-P8/images", "strecha/Herz-Jesus-P8", []),
    "sceaux": ("sceaux_castle/images", None, ["--camera-mode", "single", "--camera-model", "SIMPLE_PINHOLE"]),
    "monstree": ("monstree/images", None, ["--camera-mode", "per_image", "--camera-model", "SIMPLE_RADIAL"]),
}
METHODS = ("sequential", "retrieval", "overlap-score")


def top_n_recall(pairs: list[tuple[str, str]], names: list[str], shared: np.ndarray, n: int) -> float:
    """Mean over images of the share of their ``n`` partners sharing the most points (``shared``, ``(m, m)``)
    that ``pairs`` hold (each image's partners with a shared point, at most ``n``)."""
    index = {name: i for i, name in enumerate(names)}
    partners = [set() for _ in names]
    for a, b in pairs:
        partners[index[a]].add(index[b])
        partners[index[b]].add(index[a])
    shares = []
    for i, row in enumerate(shared):
        best = [j for j in np.argsort(-row, kind="stable")[:n] if row[j] > 0]
        if best:
            shares.append(len(partners[i] & set(best)) / len(best))
    return float(np.mean(shares)) if shares else float("nan")


def run_pairs(images: Path, out: Path, flags: list[str]) -> tuple[Path, float]:
    """``oetr pairs FLAGS`` into ``out/pairs.txt``: the file and the CPU seconds it took."""
    out.mkdir(parents=True, exist_ok=True)
    start = time.process_time()
    assert oetr(["pairs", "--images", str(images), "--out", str(out / "pairs.txt"), *flags]) == 0
    return out / "pairs.txt", time.process_time() - start


def match_and_reconstruct(images: Path, pairs: Path, out: Path, long_side: int, sfm_flags: list[str]):
    """``oetr match`` (plain SIFT) and ``oetr reconstruct``: the result and the (wall, CPU) seconds of matching."""
    start, cpu = time.perf_counter(), time.process_time()
    match = ["match", "--images", str(images), "--pairs", str(pairs), "--out", str(out / "match")]
    assert oetr([*match, "--overlap", "none", "--matcher", "sift", "--long-side", str(long_side), "-q"]) == 0
    match_s = time.perf_counter() - start, time.process_time() - cpu
    rec = ["reconstruct", "--images", str(images), "--matches", str(out / "match"), "--out", str(out / "sfm")]
    assert oetr([*rec, "--threads", "1", *sfm_flags]) in (0, 2)  # 2: no model, 0 registered
    return load_result(out / "sfm"), match_s


def row(set_name, method, n, pairs, pairs_s, recall, result, match_s, truth) -> str:
    s = result.stats
    accuracy = pose_accuracy(result.poses, truth) if result.poses else None
    rot = accuracy.median_rotation_error if accuracy else None
    pos = accuracy.median_position_error / accuracy.scene_extent if accuracy and rot is not None else None
    return (
        f"| {set_name} | {method} | {n} | {pairs} | {pairs_s:.1f} | {recall:.2f} | "
        f"{match_s[0]:.0f} | {match_s[1]:.0f} | "
        f"{s.num_registered}/{s.num_images} | {s.num_points3D} | "
        f"{'-' if rot is None else f'{rot:.2f}'} | {'-' if pos is None else f'{100 * pos:.2f}'} |"
    )


def bench_set(name: str, args: argparse.Namespace) -> list[str]:
    folder, gt_scene, sfm_flags = SETS[name]
    images, out = args.data / folder, args.out / name
    names = folder_images(images)
    pairs, pairs_s = run_pairs(images, out / "exhaustive", ["--exhaustive"])
    reference, match_s = match_and_reconstruct(images, pairs, out / "exhaustive", args.long_side, sfm_flags)
    if reference.model_dir is None:
        return [f"| {name} | exhaustive | - | no model: nothing to compare |"]
    model = read_colmap_model(reference.model_dir)
    shared = shared_points(model, names)
    truth = ground_truth(args.data / gt_scene) if gt_scene else {k: (None, p) for k, p in reference.poses.items()}
    count = len(read_pairs(pairs).pairs)
    rows = [row(name, "exhaustive", "-", count, pairs_s, 1.0, reference, match_s, truth)]
    print(rows[-1], flush=True)
    if args.descriptors:
        print(descriptor_rows(name, images, names, shared, args.n, args.long_side), flush=True)
    for n in args.n:
        for method in METHODS:
            run_dir = out / f"{method}-{n}"
            flags = [f"--{method}", str(n)] + ([] if method == "sequential" else ["--long-side", str(args.long_side)])
            pairs, pairs_s = run_pairs(images, run_dir, flags)
            chosen = [(p.name0, p.name1) for p in read_pairs(pairs).pairs]
            result, match_s = match_and_reconstruct(images, pairs, run_dir, args.long_side, sfm_flags)
            rows.append(row(name, method, n, len(chosen), pairs_s, top_n_recall(chosen, names, shared, n), result,
                            match_s, truth))  # fmt: skip
            print(rows[-1], flush=True)
    return rows


def descriptor_rows(set_name: str, images: Path, names: list[str], shared: np.ndarray, ns, long_side: int) -> str:
    """The top-N recall of each candidate global descriptor on one set (a markdown table)."""
    lines = [f"\n| {set_name}: descriptor | CPU ms/image | " + " | ".join(f"top-{n} recall" for n in ns) + " |"]
    lines.append("|---|---|" + "---|" * len(ns))
    for label, describe in CANDIDATES.items():
        start = time.process_time()
        descriptors = describe([str(images / n) for n in names], long_side)
        ms = 1000 * (time.process_time() - start) / len(names)
        similarity = descriptors @ descriptors.T
        recalls = [top_n_recall(top_pairs(names, similarity, n), names, shared, n) for n in ns]
        lines.append(f"| {label} | {ms:.0f} | " + " | ".join(f"{r:.2f}" for r in recalls) + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("../shared/data"))
    parser.add_argument("--sets", default=",".join(SETS))
    parser.add_argument("--n", type=lambda s: [int(v) for v in s.split(",")], default=[3, 5])
    parser.add_argument("--long-side", type=int, default=640)
    parser.add_argument("--descriptors", action="store_true", help="also compare the candidate global descriptors")
    parser.add_argument("--out", type=Path, default=Path("bench_out/pairs"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = []
    for name in args.sets.split(","):
        if not (args.data / SETS[name][0]).is_dir():
            print(f"{name}: {args.data / SETS[name][0]} absent, skipped")
            continue
        rows += bench_set(name, args)
    print(
        "\n| set | pairs by | N | pairs | pairs CPU s | top-N recall | match s | match CPU s | registered | points | "
        "rot° | pos % |"
    )
    print("|" + "---|" * 12)
    print("\n".join(rows))


if __name__ == "__main__":
    main()
