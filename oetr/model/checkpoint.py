"""Checkpoint contents into a network: the config checked, the weights checked and loaded.

The file format itself (``torch.save``'d ``{"oetr_config", "state_dict"}``, Lightning prefixes) is read
by :func:`oetr.inference.read_checkpoint`. Parameter names are those of the modules as they are (the
shipped weights and training checkpoints hold them), so no key is renamed on loading.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from .. import inference
from .config import OETRConfig

SHIPPED_WEIGHTS = Path(__file__).resolve().parents[1] / "weights" / "oetr-lite.pt"  # see weights/MODEL_CARD.md


def checkpoint_config(path: str | Path, config: dict) -> OETRConfig:
    """The :class:`OETRConfig` stored in checkpoint ``path`` (fields it lacks take the ``paper`` defaults).

    Raises:
        oetr.inference.CheckpointError: unknown fields or invalid values.
    """
    try:
        return OETRConfig.from_dict(config)
    except (TypeError, ValueError) as e:
        raise inference.CheckpointError(path, f"bad 'oetr_config': {e}") from e


def load_weights(model: nn.Module, state: dict[str, torch.Tensor], path: str | Path) -> None:
    """Load ``state`` into ``model`` strictly: every parameter and buffer, of the right shape.

    Raises:
        oetr.inference.CheckpointError: missing or unexpected keys, or shape mismatches (``path`` names the file).
    """
    missing, unexpected = model.state_dict().keys() - state.keys(), state.keys() - model.state_dict().keys()
    if missing or unexpected:
        raise inference.CheckpointError(
            path,
            f"weights do not fit the config (missing {sorted(missing)[:3]}, unexpected {sorted(unexpected)[:3]})",
        )
    try:
        model.load_state_dict(state)
    except RuntimeError as e:  # shape mismatches
        raise inference.CheckpointError(path, f"weights do not fit the config: {e}") from e
