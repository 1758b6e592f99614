"""How ``oetr evaluate`` matches and measures every pair (:class:`EvaluationSettings`)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from oetr.eval.metrics import RANSAC_THRESHOLD
from oetr.geometry.estimators import ESTIMATORS
from oetr.guidance.settings import GuidanceSettings
from oetr.utils.settings_flags import POSES, comma_numbers, comma_separated, setting


@dataclass(frozen=True)
class EvaluationSettings(GuidanceSettings):
    """How every pair is matched (:class:`~oetr.guidance.settings.GuidanceSettings`) and measured.

    Attributes:
        estimators: pose estimators (:data:`oetr.geometry.estimators.ESTIMATORS`); the first gives the main metrics.
        ransac_threshold: inlier threshold of the main metrics, pixels at the plain matching resolution.
        threshold_sweep: more thresholds (same units) every estimator is run at; the report gives each
            estimator's best (:func:`oetr.eval.report.sweep_summary`).
    """

    estimators: tuple[str, ...] = setting(
        ("ransac",),
        "pose estimators, comma-separated: ransac (OpenCV, the field's protocol), magsac (OpenCV USAC MAGSAC++), "
        "poselib (LO-RANSAC with refinement, as LightGlue/glue-factory); the first gives the main table "
        "(default ransac)",
        POSES,
        flag="estimator",
        type=comma_separated(ESTIMATORS, "pose estimators"),
        metavar="NAMES",
    )
    ransac_threshold: float = setting(
        RANSAC_THRESHOLD,
        "inlier threshold of the main table, pixels at the --long-side resolution",
        POSES,
        type=float,
        metavar="PX",
    )
    threshold_sweep: tuple[float, ...] = setting(
        (),
        "more thresholds (same units) every estimator runs at; the report gives each estimator's AUC at its best "
        "one, as glue-factory does (e.g. 0.5,1,1.5,2,2.5,3; default none)",
        POSES,
        flag="sweep",
        type=comma_numbers,
        metavar="PX,PX,...",
    )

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
        super().__post_init__()

    @property
    def thresholds(self) -> list[float]:
        """Every threshold the estimators run at: the main one and the sweep, ascending."""
        return sorted({self.ransac_threshold, *self.threshold_sweep})

    def matching(self, mode: str) -> dict:
        """The settings that shape ``mode``'s matches (part of their cache identity)."""
        check = self.check_of(mode)
        return {
            "long_side": self.long_side,
            "min_matches": self.min_matches,
            "min_box_side": self.min_box_side,
            "box_margin": self.margin_of(mode),
            **({"check": asdict(check)} if check is not None else {}),
        }
