"""What the ``oetr`` subcommands share: the one-line user error, the network loader, and the options
of matching and overlap estimation (``oetr evaluate`` and ``oetr match`` spell them alike)."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import torch

from oetr.data.images import MAX_PIXELS
from oetr.guidance.check import GuidanceCheck
from oetr.guidance.first_pass import MatchesOverlap
from oetr.guidance.modes import MATCHES, MODEL
from oetr.guidance.settings import GuidanceSettings
from oetr.matchers import MATCHERS, FeatureMatcher, make_matcher
from oetr.model import OETR

MIN_LONG_SIDE = 32  # px: the coarsest network stride
CHECKED, ALWAYS = "checked", "always"
GUIDANCE = (CHECKED, ALWAYS)  # --guidance: the per-pair decision, or the crops every time


class CommandError(Exception):
    """A user-facing problem, printed as one ``error:`` line."""


def add_max_pixels(p: argparse.ArgumentParser) -> None:
    """``--max-pixels``: images above it are refused from their headers, before any decoding."""
    p.add_argument(
        "--max-pixels",
        type=int,
        default=MAX_PIXELS,
        metavar="N",
        help=f"refuse images of more pixels, read from their header first (default {MAX_PIXELS:,})",
    )


def check_max_pixels(args: argparse.Namespace) -> None:
    if args.max_pixels < 1:
        raise CommandError("--max-pixels must be at least 1")


def load_model(checkpoint: Path | None, device: torch.device) -> OETR:
    """The network of ``checkpoint``, or the shipped lite model (:meth:`OETR.pretrained`) when ``None``."""
    if checkpoint is None:
        return OETR.pretrained(map_location=device)
    return OETR.from_checkpoint(checkpoint, map_location=device)


def long_side(text: str) -> int | None:
    """``--long-side``: a number of pixels, or ``native`` (``None``: the images' own size)."""
    if text == "native":
        return None
    if not text.isdigit():
        raise argparse.ArgumentTypeError(f"expected a number of pixels or 'native', got {text!r}")
    return int(text)


def add_matching_options(
    p: argparse.ArgumentParser,
    default_long_side: int,
    long_side_help: str = "plain matching resizes images to this long side, guided crops are capped at it",
) -> None:
    """``--matcher``, ``--max-keypoints``, ``--long-side``, ``--min-matches`` and ``--device``."""
    p.add_argument("--matcher", choices=list(MATCHERS), default="sift", help="local features (default sift)")
    p.add_argument(
        "--max-keypoints",
        type=int,
        metavar="N",
        help="keypoints per image, the strongest (default: the matcher's; sift 8192, detected at COLMAP's threshold "
        "so that this budget is what limits it)",
    )
    p.add_argument(
        "--long-side",
        type=long_side,
        default=default_long_side,
        metavar="PX",
        help=f"{long_side_help}; 'native' keeps the images' size (default {default_long_side})",
    )
    p.add_argument(
        "--min-matches",
        type=int,
        default=GuidanceSettings.min_matches,
        metavar="N",
        help=f"guided results with fewer fall back (default {GuidanceSettings.min_matches})",
    )
    p.add_argument("--device", help="torch device of the model and learned matchers (default: cuda if available)")


def add_overlap_options(p: argparse.ArgumentParser, default_box_margin: float) -> None:
    """``--checkpoint`` and ``--guidance``/``--plain-enough`` (``model``), ``--matches-matcher``/
    ``--matches-long-side`` (``matches``), ``--box-margin`` and ``--model-threads``."""
    p.add_argument(
        "--checkpoint",
        type=Path,
        metavar="FILE",
        help="the OETR checkpoint of --overlap model (default: the shipped lite model)",
    )
    p.add_argument(
        "--matches-matcher",
        choices=list(MATCHERS),
        default="sift",
        help="--overlap matches: matcher of the first pass (default sift)",
    )
    p.add_argument(
        "--matches-long-side",
        type=int,
        default=MatchesOverlap.long_side,
        metavar="PX",
        help=f"--overlap matches: long side of the first pass (default {MatchesOverlap.long_side})",
    )
    p.add_argument(
        "--box-margin",
        type=float,
        default=default_box_margin,
        metavar="F",
        help="widen estimated boxes (model, matches) by this fraction of their size on every side before "
        f"guiding (default {default_box_margin:g}; ground-truth boxes never)",
    )
    p.add_argument(
        "--guidance",
        choices=GUIDANCE,
        default=CHECKED,
        help="--overlap model: 'checked' (default) matches the whole images first and keeps them when they have "
        "--plain-enough verified inliers, else also the crops, keeping whichever result's verified inliers cover "
        "more of the images (oetr/guidance/check.py); 'always' matches the crops every time",
    )
    p.add_argument(
        "--plain-enough",
        type=int,
        default=GuidanceCheck.plain_enough,
        metavar="N",
        help="--guidance checked: plain results with this many verified inliers are kept without trying the "
        f"boxes (default {GuidanceCheck.plain_enough}; 0: always compare both)",
    )
    p.add_argument(
        "--model-threads",
        type=int,
        default=GuidanceSettings.model_threads,
        metavar="N",
        help=f"torch threads of --overlap model's predictions (default {GuidanceSettings.model_threads}: fastest "
        "between matching calls)",
    )


def check_options(args: argparse.Namespace, modes: Sequence[str]) -> None:
    """The checks of :func:`add_matching_options` and :func:`add_overlap_options` for ``modes``."""
    if args.checkpoint is not None and MODEL not in modes:
        raise CommandError("--checkpoint is only used by --overlap model")
    if args.plain_enough < 0:
        raise CommandError("--plain-enough must not be negative")
    if args.matches_long_side < MIN_LONG_SIDE:
        raise CommandError(f"--matches-long-side must be at least {MIN_LONG_SIDE}")
    if args.max_keypoints is not None and args.max_keypoints < 1:
        raise CommandError("--max-keypoints must be at least 1")
    if args.min_matches < 0:
        raise CommandError("--min-matches must not be negative")


def guidance_check(args: argparse.Namespace) -> GuidanceCheck | None:
    """The guidance check of ``--guidance``/``--plain-enough`` (``None`` for ``always``)."""
    return GuidanceCheck(plain_enough=args.plain_enough) if args.guidance == CHECKED else None


def _loaded(build):
    try:
        return build()
    except FileNotFoundError as e:  # learned matchers without their weights
        raise CommandError(str(e)) from e


def build_matcher(args: argparse.Namespace, device: torch.device) -> FeatureMatcher:
    """The matcher of ``--matcher``/``--max-keypoints`` on ``device``."""
    return _loaded(lambda: make_matcher(args.matcher, max_keypoints=args.max_keypoints, device=str(device)))


def build_overlap_sources(
    args: argparse.Namespace, modes: Sequence[str], device: torch.device
) -> tuple[OETR | None, MatchesOverlap | None]:
    """The network (for ``model``) and the first pass (for ``matches``) that ``modes`` need, loaded now."""
    model = load_model(args.checkpoint, device) if MODEL in modes else None
    first_pass = None
    if MATCHES in modes:
        first_pass = _loaded(lambda: MatchesOverlap(args.matches_matcher, args.matches_long_side).load())
    return model, first_pass
