"""Wall-clock time per stage, to show where a build spends its time."""

from __future__ import annotations

import time
from collections import defaultdict
from contextlib import contextmanager


class StageTimer:
    """Accumulates seconds per named stage: ``with timer("score"): ...``."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)

    @contextmanager
    def __call__(self, stage: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[stage] += time.perf_counter() - start

    def add(self, seconds: dict[str, float]) -> None:
        """Add the seconds of another timer's stages (a task run elsewhere for the same scene)."""
        for stage, s in seconds.items():
            self.seconds[stage] += s

    def as_dict(self) -> dict[str, float]:
        return {stage: round(s, 3) for stage, s in sorted(self.seconds.items())}
