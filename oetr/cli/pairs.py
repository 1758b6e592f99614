"""``oetr pairs``: a pairs file in hloc's format for the images of a folder.

Every pair (``--exhaustive``, ``n (n - 1) / 2``), each image with the next N by name (``--sequential``), with
its N most similar by a global descriptor (``--retrieval``, :mod:`oetr.pair_selection.retrieval`), with the N sharing
the most 3D points in an existing COLMAP model (``--covisibility``, :mod:`oetr.pair_selection.covisibility`), or
with the N of largest overlap predicted by the OETR network among its retrieval candidates (``--overlap-score``,
:mod:`oetr.pair_selection.overlap`). Pairs are unordered and listed once (:func:`oetr.hloc.pair_lists.top_pairs`).
"""

from __future__ import annotations

import argparse
import time
from functools import partial
from pathlib import Path

import numpy as np

from oetr.cli.common import MIN_LONG_SIDE, CommandError, load_model
from oetr.data.images import read_image_file
from oetr.hloc.pair_lists import exhaustive_pairs, folder_images, sequential_pairs, top_pairs, write_pairs
from oetr.pair_selection.retrieval import LONG_SIDE

CANDIDATES = 2  # --overlap-score: candidates per image, as a multiple of N


def add_pairs(subparsers) -> None:
    p = subparsers.add_parser(
        "pairs",
        help="write a pairs file for the images of a folder (exhaustive, sequential, retrieval, covisibility, "
        "predicted overlap)",
        description="List the images under --images (sub-folders included, sorted by name) and write the "
        "pairs to match, 'name0 name1' a line (hloc's format), each pair once: every pair (--exhaustive), each "
        "image with the next N in name order (--sequential N), with its N most similar images by a global "
        "descriptor (--retrieval N: VLAD of the shipped network's XFeat features), with the N sharing the most "
        "3D points in a COLMAP model (--covisibility N --model DIR), or with the N of largest overlap predicted "
        "by the OETR network among its --candidates most similar (--overlap-score N: one network call per "
        "candidate pair).",
    )
    p.add_argument("--images", type=Path, required=True, metavar="DIR", help="the image folder")
    p.add_argument("--out", type=Path, required=True, metavar="FILE", help="the pairs file to write")
    how = p.add_mutually_exclusive_group(required=True)
    how.add_argument("--exhaustive", action="store_true", help="every pair of images once")
    how.add_argument("--sequential", type=int, metavar="N", help="each image with the next N in name order")
    how.add_argument("--retrieval", type=int, metavar="N", help="each image with its N most similar images")
    how.add_argument("--covisibility", type=int, metavar="N", help="each image with the N sharing most 3D points")
    how.add_argument(
        "--overlap-score", type=int, metavar="N", help="each image with the N of largest predicted overlap"
    )
    p.add_argument("--model", type=Path, metavar="DIR", help="--covisibility: the COLMAP model (e.g. sfm/sparse/0)")
    p.add_argument(
        "--candidates",
        type=int,
        metavar="K",
        help=f"--overlap-score: each image's K most similar images are scored (default {CANDIDATES} x N)",
    )
    p.add_argument(
        "--long-side",
        type=int,
        default=LONG_SIDE,
        metavar="PX",
        help=f"--retrieval, --overlap-score: long side of the images for their descriptors (default {LONG_SIDE})",
    )
    p.add_argument(
        "--checkpoint",
        type=Path,
        metavar="FILE",
        help="--overlap-score: the OETR checkpoint (default: the shipped one)",
    )
    p.add_argument("--device", default="cpu", help="--overlap-score: torch device of the network (default cpu)")
    p.set_defaults(run=run_pairs)


def _check(args: argparse.Namespace) -> None:
    for flag in ("sequential", "retrieval", "covisibility", "overlap_score"):
        value = getattr(args, flag)
        if value is not None and value < 1:
            raise CommandError(f"--{flag.replace('_', '-')} needs at least 1 neighbour, got {value}")
    if (args.model is not None) != (args.covisibility is not None):
        raise CommandError("--covisibility and --model go together")
    if args.candidates is not None and args.overlap_score is None:
        raise CommandError("--candidates is only used by --overlap-score")
    if args.candidates is not None and args.candidates < args.overlap_score:
        raise CommandError(f"--candidates ({args.candidates}) must be at least --overlap-score ({args.overlap_score})")
    if args.checkpoint is not None and args.overlap_score is None:
        raise CommandError("--checkpoint is only used by --overlap-score")
    if args.long_side < MIN_LONG_SIDE:
        raise CommandError(f"--long-side must be at least {MIN_LONG_SIDE}")


def _read_bgr(folder: Path, name: str) -> np.ndarray:
    """``(H, W, 3)`` uint8 BGR of an image of the folder (:func:`oetr.data.images.read_image_file`)."""
    return read_image_file(folder / name, color="bgr")


def _retrieval_scores(args: argparse.Namespace, names: list[str]) -> np.ndarray:
    from oetr.pair_selection.retrieval import global_descriptors, similarity

    return similarity(global_descriptors(partial(_read_bgr, args.images), names, args.long_side))


def _covisibility_scores(args: argparse.Namespace, names: list[str]) -> tuple[np.ndarray, str]:
    from oetr.data.colmap_model import read_colmap_model
    from oetr.pair_selection.covisibility import model_images, shared_points

    reconstruction = read_colmap_model(args.model)
    registered = model_images(reconstruction)
    absent = sorted(set(registered) - set(names))
    if absent:
        shown = ", ".join(absent[:3]) + (", ..." if len(absent) > 3 else "")
        raise CommandError(f"{args.model}: {len(absent)} of its images are not in {args.images} ({shown})")
    counts = shared_points(reconstruction, names)
    if not counts.any():
        raise CommandError(f"{args.model}: no two of its images share a 3D point")
    unplaced = len(names) - len(registered)
    note = f"; {unplaced} image(s) of the folder not in the model, left unpaired" if unplaced else ""
    return np.where(counts > 0, counts, -np.inf), note


def _overlap_scores(args: argparse.Namespace, names: list[str]) -> tuple[np.ndarray, str]:
    from oetr.pair_selection.overlap import overlap_scores
    from oetr.utils.device import torch_device

    k = args.candidates or CANDIDATES * args.overlap_score
    candidates = top_pairs(names, _retrieval_scores(args, names), k)
    model = load_model(args.checkpoint, torch_device(args.device))
    scores = overlap_scores(model, partial(_read_bgr, args.images), names, candidates)
    return scores, f"; {len(candidates)} network calls on the {k} most similar images of each"


def run_pairs(args) -> int:
    _check(args)
    names = folder_images(args.images)
    if len(names) < 2:
        raise CommandError(f"{args.images}: {len(names)} image(s) found, a pair needs 2")
    start, note = time.perf_counter(), ""
    if args.exhaustive:
        pairs = exhaustive_pairs(names)
    elif args.sequential is not None:
        pairs = sequential_pairs(names, args.sequential)
    elif args.retrieval is not None:
        pairs = top_pairs(names, _retrieval_scores(args, names), args.retrieval)
    elif args.covisibility is not None:
        scores, note = _covisibility_scores(args, names)
        pairs = top_pairs(names, scores, args.covisibility)
    else:
        scores, note = _overlap_scores(args, names)
        pairs = top_pairs(names, scores, args.overlap_score)
    try:
        write_pairs(args.out, pairs)
    except OSError as e:
        raise CommandError(f"{args.out}: cannot write the pairs file ({e.strerror or e})") from e
    print(f"wrote {len(pairs)} pairs of {len(names)} images to {args.out} in {time.perf_counter() - start:.1f} s{note}")
    return 0
