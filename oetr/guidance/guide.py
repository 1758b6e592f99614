"""The one entry point of guided matching: :func:`guide_pair` matches a pair as its overlap mode and the
settings say, so that ``oetr evaluate``, ``oetr match``, training's validation and the benchmarks make one call.

It owns the three choices every caller used to make itself:

* **the policy**: ``none`` matches the whole images (plain); a mode with a guidance check
  (:meth:`GuidanceSettings.check_of`: ``model`` under the default ``--guidance checked``) is matched by
  :func:`oetr.guidance.check.checked_match` (plain first, the boxes only where plain matching is not enough, the
  guided result only where it verifies better); every other mode by :func:`oetr.guidance.matching.match_pair`
  with its boxes (always guided, falling back on degenerate boxes and too few matches);
* **the margin rule**: estimated boxes are widened by ``box_margin`` (:meth:`GuidanceSettings.margin_of`), the
  ground truth's are not;
* **the long side** of a pair (:meth:`GuidanceSettings.pair_long_side`: ``oetr match`` never enlarges a pair of
  small images).

The window plan itself (whole windows, the margin, crops and resizes) is :func:`oetr.guidance.matching.plan_windows`
and :func:`~oetr.guidance.matching.whole_windows`, used by both policies.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from oetr.guidance.check import Boxes, checked_match
from oetr.guidance.matching import PairMatches, WindowMatcher, match_pair
from oetr.guidance.modes import NONE
from oetr.guidance.settings import GuidanceSettings
from oetr.matchers import Matcher, Matches


def guide_pair(
    matcher: Matcher | WindowMatcher,
    image0: np.ndarray,
    image1: np.ndarray,
    mode: str,
    estimate_boxes: Callable[[], Boxes],
    settings: GuidanceSettings,
    plain: Matches | None = None,
) -> tuple[PairMatches, Boxes]:
    """Match two RGB uint8 images ``(H, W, 3)`` in overlap ``mode`` (the module docstring's policies).

    Args:
        matcher: any :class:`~oetr.matchers.Matcher` (it sees the crops), or a
            :class:`~oetr.guidance.matching.WindowMatcher`.
        estimate_boxes: returns the mode's ``(4,)`` xyxy boxes in image pixels; not called for ``none``, nor by a
            check that keeps plain matching first. What it raises propagates.
        plain: the plain result of these images at the pair's long side, when the caller has it already (the
            ``none`` mode of ``oetr evaluate``): a checked mode does not match it again.
    Returns:
        The result (``path``, ``reason`` and, when checked, ``verified`` say what was done and why) and the boxes
        it was guided by (``None, None`` when none were asked for).
    """
    long_side = settings.pair_long_side(image0.shape, image1.shape)
    if mode == NONE:
        return match_pair(matcher, image0, image1, long_side=long_side), (None, None)
    margin, check = settings.margin_of(mode), settings.check_of(mode)
    if check is not None:
        return checked_match(
            matcher, image0, image1, estimate_boxes, check, long_side=long_side,
            min_box_side=settings.min_box_side, box_margin=margin, plain=plain,
        )  # fmt: skip
    boxes = estimate_boxes()
    result = match_pair(
        matcher, image0, image1, *boxes, long_side=long_side, min_matches=settings.min_matches,
        min_box_side=settings.min_box_side, box_margin=margin,
    )  # fmt: skip
    return result, boxes
