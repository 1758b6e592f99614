"""What the ``oetr`` subcommands share: the one-line user error, the network loader, and the options
of matching and overlap estimation (``oetr evaluate`` and ``oetr match`` spell them alike)."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import TypeVar

import torch

from oetr.data.images import DECODER_MAX_PIXELS, MAX_LONG_SIDE, MAX_PIXELS
from oetr.guidance.check import GuidanceCheck
from oetr.guidance.first_pass import MatchesOverlap
from oetr.guidance.modes import MATCHES, MODEL
from oetr.guidance.settings import GuidanceSettings
from oetr.matchers import MATCHERS, FeatureMatcher, make_matcher
from oetr.model import OETR
from oetr.utils.settings_flags import GUIDANCE, MATCHING, add_setting_flags, argument_group, flag_values

MIN_LONG_SIDE = 32  # px: the coarsest network stride
CHECKPOINT_HELP = "a checkpoint: the toolkit's, a Lightning one, or the official code's oetr.pth"
CHECKED, ALWAYS = "checked", "always"
GUIDANCE_POLICIES = (CHECKED, ALWAYS)  # --guidance: the per-pair decision, or the crops every time
FIRST_PASS = "matches"  # the prefix of the first pass's flags: --matches-matcher, --matches-long-side
S = TypeVar("S", bound=GuidanceSettings)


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
    """Refuse a ``--max-pixels`` outside ``1..DECODER_MAX_PIXELS`` (OpenCV decodes no larger image)."""
    if not 1 <= args.max_pixels <= DECODER_MAX_PIXELS:
        raise CommandError(
            f"--max-pixels must be in 1..{DECODER_MAX_PIXELS:,} (OpenCV decodes no larger image), got {args.max_pixels}"
        )


def load_model(checkpoint: Path | None, device: torch.device) -> OETR:
    """The network of ``checkpoint``, or the shipped lite model (:meth:`OETR.pretrained`) when ``None``."""
    if checkpoint is None:
        return OETR.pretrained(map_location=device)
    return OETR.from_checkpoint(checkpoint, map_location=device)


def add_matcher_options(p: argparse.ArgumentParser) -> None:
    """``--matcher``, ``--max-keypoints`` and ``--device``: the matcher, built by :func:`build_matcher`."""
    matching = argument_group(p, MATCHING)
    matching.add_argument("--matcher", choices=list(MATCHERS), default="sift", help="local features (default sift)")
    matching.add_argument(
        "--max-keypoints",
        type=int,
        metavar="N",
        help="keypoints per image, the strongest (default: the matcher's; sift 8192, detected at COLMAP's threshold "
        "so that this budget is what limits it)",
    )
    matching.add_argument(
        "--device", help="torch device of the model and learned matchers (default: cuda if available)"
    )


def add_guidance_options(p: argparse.ArgumentParser, settings: type[GuidanceSettings]) -> None:
    """The flags of ``settings`` (:func:`~oetr.utils.settings_flags.add_setting_flags`), ``--checkpoint`` and
    ``--guidance`` (``model``) with the check's ``--plain-enough``, and the first pass's ``--matches-*``
    (``matches``)."""
    add_setting_flags(p, settings)
    guidance = argument_group(p, GUIDANCE)
    guidance.add_argument(
        "--checkpoint",
        type=Path,
        metavar="FILE",
        help=f"--overlap model: {CHECKPOINT_HELP} (default: the shipped lite model)",
    )
    guidance.add_argument(
        "--guidance",
        choices=GUIDANCE_POLICIES,
        default=CHECKED,
        help="--overlap model: 'checked' (default) matches the whole images first and keeps them when they have "
        "--plain-enough verified inliers, else also the crops, keeping whichever result's verified inliers cover "
        "more of the images (oetr/guidance/check.py); 'always' matches the crops every time",
    )
    add_setting_flags(p, GuidanceCheck)
    add_setting_flags(p, MatchesOverlap, prefix=FIRST_PASS)


def guidance_settings(args: argparse.Namespace, settings: type[S], **values) -> S:
    """``settings`` of its flags in ``args``, with the check of ``--guidance``/``--plain-enough`` and ``values``."""
    check = GuidanceCheck(**flag_values(args, GuidanceCheck)) if args.guidance == CHECKED else None
    return settings(**flag_values(args, settings), check=check, **values)


def check_options(args: argparse.Namespace, modes: Sequence[str]) -> None:
    """The checks of :func:`add_matcher_options` and :func:`add_guidance_options` for ``modes`` that the settings
    classes do not make (or make only when they are used)."""
    if args.checkpoint is not None and MODEL not in modes:
        raise CommandError("--checkpoint is only used by --overlap model")
    if args.plain_enough < 0:
        raise CommandError("--plain-enough must not be negative")
    if not MIN_LONG_SIDE <= args.matches_long_side <= MAX_LONG_SIDE:
        raise CommandError(f"--matches-long-side must be in {MIN_LONG_SIDE}..{MAX_LONG_SIDE} px")
    if args.max_keypoints is not None and args.max_keypoints < 1:
        raise CommandError("--max-keypoints must be at least 1")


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
        first_pass = _loaded(lambda: MatchesOverlap(**flag_values(args, MatchesOverlap, prefix=FIRST_PASS)).load())
    return model, first_pass
