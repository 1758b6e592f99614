"""What the ``oetr`` subcommands share: the one-line user error and the network loader."""

from __future__ import annotations

from pathlib import Path

import torch

from oetr.model import OETR

MIN_LONG_SIDE = 32  # px: the coarsest network stride


class CommandError(Exception):
    """A user-facing problem, printed as one ``error:`` line."""


def load_model(checkpoint: Path | None, device: torch.device) -> OETR:
    """The network of ``checkpoint``, or the shipped lite model (:meth:`OETR.pretrained`) when ``None``."""
    if checkpoint is None:
        return OETR.pretrained(map_location=device)
    return OETR.from_checkpoint(checkpoint, map_location=device)
