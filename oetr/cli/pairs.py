"""``oetr pairs``: a pairs file in hloc's format for the images of a folder.

Every pair (``--exhaustive``, ``n (n - 1) / 2``), each image with the next N by name (``--sequential``), with
its N most similar by a global descriptor (``--retrieval``, :mod:`oetr.pair_selection.retrieval`), with the N sharing
the most 3D points in an existing COLMAP model (``--covisibility``, :mod:`oetr.pair_selection.covisibility`), or
with the N of largest overlap predicted by the OETR network among its retrieval candidates (``--overlap-score``,
:mod:`oetr.pair_selection.overlap`). Pairs are unordered and listed once (:func:`oetr.hloc.pair_lists.top_pairs`).
The images are those :func:`oetr.hloc.pair_lists.list_folder_images` finds: symbolic links followed, a folder it
cannot list or a name a pairs file cannot hold an error, not a gap in the file.
"""

from __future__ import annotations

import argparse
import time
from functools import partial
from pathlib import Path

import numpy as np

from oetr.cli.common import CHECKPOINT_HELP, MIN_LONG_SIDE, CommandError, load_model
from oetr.data.images import MAX_LONG_SIDE, read_image_file
from oetr.hloc.pair_lists import (
    exhaustive_pairs,
    list_folder_images,
    sequential_pairs,
    shown,
    top_pairs,
    write_pairs,
)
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
        "candidate pair). Symbolic links inside --images are followed, files and folders alike (each real folder "
        "listed once, so a link loop ends), and named by their own path under --images.",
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
        help="--retrieval, --overlap-score: long side of the images for their descriptors, at most "
        f"{MAX_LONG_SIDE}; smaller images are not enlarged (default {LONG_SIDE})",
    )
    p.add_argument(
        "--checkpoint",
        type=Path,
        metavar="FILE",
        help=f"--overlap-score: {CHECKPOINT_HELP} (default: the shipped one)",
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
    if not MIN_LONG_SIDE <= args.long_side <= MAX_LONG_SIDE:  # before any image is read or resized
        raise CommandError(f"--long-side must be in [{MIN_LONG_SIDE}, {MAX_LONG_SIDE}] px, got {args.long_side}")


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


def _skipped_note(links: list[str]) -> str:
    """The summary's words on folder links not followed (their folder was listed already: a loop, or a second
    link to one folder)."""
    if not links:
        return ""
    shown_links = ", ".join(shown(link) for link in links[:3]) + (", ..." if len(links) > 3 else "")
    return f"; {len(links)} folder link(s) to a folder listed already, not followed ({shown_links})"


def _choose(args: argparse.Namespace, names: list[str]) -> tuple[list[tuple[str, str]], str]:
    """The pairs of the chosen way, and what the summary says of how they were found."""
    if args.exhaustive:
        return exhaustive_pairs(names), ""
    if args.sequential is not None:
        return sequential_pairs(names, args.sequential), ""
    if args.retrieval is not None:
        return top_pairs(names, _retrieval_scores(args, names), args.retrieval), ""
    if args.covisibility is not None:
        scores, note = _covisibility_scores(args, names)
        return top_pairs(names, scores, args.covisibility), note
    scores, note = _overlap_scores(args, names)
    return top_pairs(names, scores, args.overlap_score), note


def run_pairs(args) -> int:
    _check(args)
    listing = list_folder_images(args.images)
    names = listing.names
    if len(names) < 2:
        raise CommandError(f"{shown(args.images)}: {len(names)} image(s) found, a pair needs 2")
    start = time.perf_counter()
    pairs, note = _choose(args, names)
    try:
        write_pairs(args.out, pairs)
    except OSError as e:
        raise CommandError(f"{shown(args.out)}: cannot write the pairs file ({e.strerror or e})") from e
    seconds = time.perf_counter() - start
    note = _skipped_note(listing.skipped_links) + note
    print(f"wrote {len(pairs)} pairs of {len(names)} images to {shown(args.out)} in {seconds:.1f} s{note}")
    return 0
