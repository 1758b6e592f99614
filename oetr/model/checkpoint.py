"""Checkpoint contents into a network: the config checked, the weights checked and loaded.

The file format itself (``torch.save``'d ``{"oetr_config", "state_dict"}``, Lightning prefixes) is read
by :func:`oetr.model.inference.read_checkpoint`. Parameter names are those of the modules as they are (the
shipped weights and training checkpoints hold them), so no key is renamed on loading.

Nothing a checkpoint describes is allocated before it is checked: the config against
:data:`oetr.model.config.INT_LIMITS`, then the weights against a network built on the ``meta`` device
(shapes without storage) and against :data:`MAX_PARAMETERS`.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from oetr.model import inference

from .config import OETRConfig

SHIPPED_WEIGHTS = Path(__file__).resolve().parents[1] / "weights" / "oetr-lite.pt"  # see weights/MODEL_CARD.md
# Numbers in a loadable network: 7.6x the paper's 26.4 M, 800 MB of float32. The config's bounds alone
# admit products (dim 2048 with 32 layers) of many GB.
MAX_PARAMETERS = 200_000_000


def checkpoint_config(path: str | Path, config: dict) -> OETRConfig:
    """The :class:`OETRConfig` stored in checkpoint ``path`` (fields it lacks take the ``paper`` defaults).

    Raises:
        oetr.model.inference.CheckpointError: unknown fields, or values of the wrong type or out of bounds.
    """
    try:
        return OETRConfig.from_dict(config)
    except (TypeError, ValueError) as e:
        raise inference.CheckpointError(path, f"bad 'oetr_config': {e}") from e


def check_weights(skeleton: nn.Module, state: dict[str, torch.Tensor], path: str | Path) -> None:
    """Check ``state`` against ``skeleton``, the network of the checkpoint's config (on the ``meta``
    device: only its shapes and dtypes are read): its size, the keys, every tensor's shape and kind, and
    that floating-point weights are finite (in that order: a tensor is only read once its shape fits).

    Raises:
        oetr.model.inference.CheckpointError: what is wrong, naming ``path`` and the first offending key.
    """
    expected = skeleton.state_dict()
    count = sum(t.numel() for t in expected.values())
    if count > MAX_PARAMETERS:
        raise inference.CheckpointError(
            path, f"bad 'oetr_config': a network of {count:,} parameters, above the limit of {MAX_PARAMETERS:,}"
        )
    missing, unexpected = expected.keys() - state.keys(), state.keys() - expected.keys()
    if missing or unexpected:
        raise inference.CheckpointError(
            path,
            f"weights do not fit the config (missing {sorted(missing)[:3]}, unexpected {sorted(unexpected)[:3]})",
        )
    for key, want in expected.items():
        got = state[key]
        if got.shape != want.shape:
            raise inference.CheckpointError(
                path, f"weights do not fit the config: {key} is {list(got.shape)}, the network's is {list(want.shape)}"
            )
        if got.layout != torch.strided or got.dtype.is_floating_point != want.dtype.is_floating_point:
            raise inference.CheckpointError(
                path, f"weights do not fit the config: {key} is a {got.layout} {got.dtype} tensor, not {want.dtype}"
            )
        if got.dtype.is_floating_point and not bool(torch.isfinite(got).all()):
            raise inference.CheckpointError(path, f"weights hold NaN or infinite values ({key})")


def load_weights(model: nn.Module, state: dict[str, torch.Tensor], path: str | Path) -> None:
    """Load ``state``, checked by :func:`check_weights`, into ``model`` strictly.

    Raises:
        oetr.model.inference.CheckpointError: what ``load_state_dict`` still refuses (``path`` names the file).
    """
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        raise inference.CheckpointError(path, f"weights do not fit the config: {e}") from e
