"""Bad-input reporting: one clear error naming the file, or a logged and counted skip."""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

logger = logging.getLogger("datagen")


class BadInputError(Exception):
    """An input file (or folder) that cannot be used, with the reason in plain words.

    ``str(error)`` reads ``"<path>: <problem>"`` so that a CLI can print it as the only line.
    ``reason`` is a short stable key (e.g. ``"truncated-jpeg"``) used to count skips.
    """

    def __init__(self, path: str | Path, problem: str, reason: str = "bad-input"):
        super().__init__(f"{path}: {problem}")
        self.path = Path(path)
        self.problem = problem
        self.reason = reason

    def __reduce__(self):
        # Raised in a worker process, it must unpickle in the parent (the default passes args only).
        return type(self), (self.path, self.problem, self.reason)


class UsageError(Exception):
    """A command line that cannot run (a missing option, an unknown source): one ``error:`` line, exit 2."""


class ClusterError(RuntimeError):
    """The cluster could not run a build's task: its workers were lost more often than Ray retries,
    or the cluster cannot be reached. The message is one line; finished scenes are kept."""


class SkipCounter:
    """Counts skipped items by reason and logs them.

    Used wherever one bad view, pair or scene must not stop the others: the counts end up in
    summaries and manifests, so that nothing is dropped silently. The first ``LOUD`` skips of each
    reason are logged as warnings, later ones at debug level (a scene can skip thousands).
    """

    LOUD = 3

    def __init__(self) -> None:
        self.counts: Counter[str] = Counter()

    def skip(self, error: BadInputError) -> None:
        self.counts[error.reason] += 1
        n = self.counts[error.reason]
        level = logging.WARNING if n <= self.LOUD else logging.DEBUG
        suffix = f" (further '{error.reason}' skips are logged at debug level)" if n == self.LOUD else ""
        logger.log(level, "skipped %s%s", error, suffix)

    def add(self, reason: str, n: int = 1) -> None:
        """Count ``n`` skips without logging (the caller has logged them or logs a summary)."""
        if n:
            self.counts[reason] += n

    def update(self, other: SkipCounter | dict[str, int]) -> None:
        self.counts.update(other.counts if isinstance(other, SkipCounter) else other)

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def as_dict(self) -> dict[str, int]:
        return dict(sorted(self.counts.items()))

    def __repr__(self) -> str:
        return f"SkipCounter({self.as_dict()})"


@contextmanager
def naming(path: str | Path) -> Iterator[None]:
    """Give an ``OSError`` raised inside without a file name (``write`` on a full disk) the name of
    ``path``, so that its one-line message says which file could not be written."""
    try:
        yield
    except OSError as e:
        if e.filename is not None:
            raise
        raise OSError(e.errno, e.strerror or str(e), str(path)) from e
