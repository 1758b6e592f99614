"""How every pair is matched with its boxes (:class:`GuidanceSettings`): what ``oetr evaluate``
(:class:`oetr.eval.settings.EvaluationSettings`) and ``oetr match`` (:class:`oetr.hloc.match.MatchSettings`)
share, with its checks."""

from __future__ import annotations

from dataclasses import dataclass

from oetr.data.images import MAX_LONG_SIDE
from oetr.guidance.check import GuidanceCheck
from oetr.guidance.modes import GT, MODEL
from oetr.utils.settings_flags import GUIDANCE, MATCHING, pixels_or_native, setting

LONG_SIDE_HELP = (
    "plain matching resizes images to this long side, guided crops are capped at it; 'native' keeps the images' size"
)


@dataclass(frozen=True)
class GuidanceSettings:
    """The settings of guided matching, the same for every pair.

    Attributes:
        long_side: plain matching resizes each image to this long side, guided crops are capped at it
            (``None``: native size); see :func:`oetr.guidance.matching.match_pair`.
        min_matches, min_box_side: guided matching's fallback rules (see :func:`oetr.guidance.matching.match_pair`).
        box_margin: estimated boxes (``model``, ``matches``) are widened by this fraction of their size
            on every side before guiding (:func:`oetr.guidance.matching.widen_box`); ground-truth boxes are not.
        model_threads: torch threads of the model's predictions (``None``: torch's setting). One by
            default: between matching calls, with the cores busy, more threads wait for each other
            (``bench/guided.py`` measures it).
        check: the per-pair decision between the guided and the plain result of the ``model`` mode
            (:func:`oetr.guidance.check.checked_match`); ``None``: always the crops, falling back only on
            the rules of :func:`oetr.guidance.matching.match_pair` (as ``gt`` and ``matches`` are matched).
    """

    long_side: int | None = setting(640, LONG_SIDE_HELP, MATCHING, type=pixels_or_native, metavar="PX")
    min_matches: int = setting(20, "guided results with fewer fall back", MATCHING, type=int, metavar="N")
    min_box_side: float = 8.0
    box_margin: float = setting(
        0.1,
        "widen estimated boxes (model, matches) by this fraction of their size on every side before guiding "
        "(default 0.1; ground-truth boxes never)",
        GUIDANCE,
        type=float,
        metavar="F",
    )
    model_threads: int | None = setting(
        1,
        "torch threads of --overlap model's predictions (default 1: fastest between matching calls)",
        GUIDANCE,
        type=int,
        metavar="N",
    )
    check: GuidanceCheck | None = GuidanceCheck()

    def __post_init__(self):
        if self.long_side is not None and not 8 <= self.long_side <= MAX_LONG_SIDE:  # plain matching may enlarge
            raise ValueError(f"--long-side must be in 8..{MAX_LONG_SIDE} px or native, got {self.long_side}")
        if not 0 <= self.box_margin <= 1:
            raise ValueError(f"the box margin must lie in [0, 1], got {self.box_margin}")
        if self.min_matches < 0:
            raise ValueError(f"--min-matches must not be negative, got {self.min_matches}")
        if self.model_threads is not None and self.model_threads < 1:
            raise ValueError(f"the model needs at least one thread, got {self.model_threads}")

    def check_of(self, mode: str) -> GuidanceCheck | None:
        """The guidance check ``mode`` is matched with (``model`` only)."""
        return self.check if mode == MODEL else None

    def margin_of(self, mode: str) -> float:
        """The margin ``mode``'s boxes are widened by: ``box_margin`` for estimated boxes, none for the ground
        truth's (``none`` has no boxes to widen)."""
        return 0.0 if mode == GT else self.box_margin

    def pair_long_side(self, shape0: tuple[int, ...], shape1: tuple[int, ...]) -> int | None:
        """The long side a pair of images of ``(H, W, ...)`` shapes is matched at (``None``: native): ``long_side``."""
        return self.long_side
