"""How ``oetr evaluate`` matches and measures every pair (:class:`EvaluationSettings`)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from oetr.eval.metrics import RANSAC_THRESHOLD
from oetr.geometry.estimators import ESTIMATORS
from oetr.guidance.check import GuidanceCheck
from oetr.guidance.modes import GT, MODEL


@dataclass(frozen=True)
class EvaluationSettings:
    """How every pair is matched and measured.

    Attributes:
        long_side: plain matching resizes each image to this long side (``None``: native size).
        estimators: pose estimators (:data:`oetr.geometry.estimators.ESTIMATORS`); the first gives the main metrics.
        ransac_threshold: inlier threshold of the main metrics, pixels at the plain matching resolution.
        threshold_sweep: more thresholds (same units) every estimator is run at; the report gives each
            estimator's best (:func:`oetr.eval.report.sweep_summary`).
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

    long_side: int | None = 640
    estimators: tuple[str, ...] = ("ransac",)
    ransac_threshold: float = RANSAC_THRESHOLD
    threshold_sweep: tuple[float, ...] = ()
    min_matches: int = 20
    min_box_side: float = 8.0
    box_margin: float = 0.1
    model_threads: int | None = 1
    check: GuidanceCheck | None = GuidanceCheck()

    def __post_init__(self):
        unknown = [e for e in self.estimators if e not in ESTIMATORS]
        if unknown or not self.estimators or len(set(self.estimators)) != len(self.estimators):
            raise ValueError(
                f"pose estimators must be distinct ones of {', '.join(ESTIMATORS)}, got {list(self.estimators)}"
            )
        if not all(t > 0 for t in (self.ransac_threshold, *self.threshold_sweep)):
            raise ValueError(
                f"the RANSAC threshold must be positive, got {self.ransac_threshold}, "
                f"sweep {list(self.threshold_sweep)}"
            )
        if self.long_side is not None and self.long_side < 8:
            raise ValueError(f"the long side must be at least 8 px, got {self.long_side}")
        if not 0 <= self.box_margin <= 1:
            raise ValueError(f"the box margin must lie in [0, 1], got {self.box_margin}")
        if self.model_threads is not None and self.model_threads < 1:
            raise ValueError(f"the model needs at least one thread, got {self.model_threads}")

    @property
    def thresholds(self) -> list[float]:
        """Every threshold the estimators run at: the main one and the sweep, ascending."""
        return sorted({self.ransac_threshold, *self.threshold_sweep})

    def check_of(self, mode: str) -> GuidanceCheck | None:
        """The guidance check ``mode`` is matched with (``model`` only)."""
        return self.check if mode == MODEL else None

    def matching(self, mode: str) -> dict:
        """The settings that shape ``mode``'s matches (part of their cache identity)."""
        margin = 0.0 if mode == GT else self.box_margin
        check = self.check_of(mode)
        return {
            "long_side": self.long_side,
            "min_matches": self.min_matches,
            "min_box_side": self.min_box_side,
            "box_margin": margin,
            **({"check": asdict(check)} if check is not None else {}),
        }
