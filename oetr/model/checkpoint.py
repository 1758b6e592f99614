"""Checkpoint files: their format, read and written, and their contents into a network (the config checked,
the weights checked and loaded).

Checkpoints are ``torch.save``'d dicts ``{"oetr_config": dict, "state_dict": dict, ...}``, or the official code's
state dict (``oetr.pth``: :mod:`oetr.model.official_weights`, read as the ``official`` preset's weights):
``oetr_config`` is :meth:`OETRConfig.to_dict` (JSON-able), ``state_dict`` the network's tensors,
whose keys may carry a ``"model."`` prefix (a Lightning module holding the network as ``model``).
``torch.save`` writes them as zip archives of uncompressed entries; anything else is refused before
``torch.load`` runs, so that what it allocates is bounded by the file's size (a compressed entry, or a
pre-1.6 file, could declare storages of any size). Parameter names are those of the modules as they are (the
shipped weights and training checkpoints hold them), so no key is renamed on loading.

Nothing a checkpoint describes is allocated before it is checked: the config against
:data:`oetr.model.config.INT_LIMITS`, then the weights against a network built on the ``meta`` device
(shapes without storage) and against :data:`MAX_PARAMETERS`.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import torch
from torch import nn

from oetr.utils.files import replace_atomically

from .config import OFFICIAL, PRESETS, OETRConfig
from .official_weights import is_official_state_dict, toolkit_state_dict

SHIPPED_WEIGHTS = Path(__file__).resolve().parents[1] / "weights" / "oetr-lite.pt"  # see weights/MODEL_CARD.md
# Numbers in a loadable network: 7.6x the paper's 26.4 M, 800 MB of float32. The config's bounds alone
# admit products (dim 2048 with 32 layers) of many GB.
MAX_PARAMETERS = 200_000_000
CHECKPOINT_FORMAT = "oetr-checkpoint/1"
LIGHTNING_PREFIX = "model."


class CheckpointError(ValueError):
    """A file that is missing or is not an OETR checkpoint; the message names the file."""

    def __init__(self, path: str | Path, problem: str):
        super().__init__(f"{path}: {problem}")
        self.path = Path(path)


def write_checkpoint(path: str | Path, config: dict, state_dict: dict[str, torch.Tensor]) -> None:
    """Write the checkpoint format of the module docstring, whole or not at all (an earlier file stays)."""
    checkpoint = {"format": CHECKPOINT_FORMAT, "oetr_config": config, "state_dict": state_dict}
    replace_atomically(path, lambda file: torch.save(checkpoint, file))


def read_checkpoint(path: str | Path, map_location="cpu") -> tuple[dict, dict[str, torch.Tensor]]:
    """Read ``(config, state_dict)`` from a checkpoint, with the ``"model."`` prefix stripped.

    Loads with ``weights_only=True``: no pickled code runs. When any key carries the prefix, keys
    without it (other parts of a Lightning module) are dropped.

    Raises:
        CheckpointError: missing file, not loadable, or not in the checkpoint format.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(path, "no such checkpoint file")
    _check_archive(path)
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # pickle, zip and EOF errors alike mean "not a checkpoint"
        problem = "not a PyTorch checkpoint, or one holding more than tensors and plain data"
        raise CheckpointError(path, f"{problem} (torch.load with weights_only=True: {type(e).__name__})") from e
    if isinstance(ckpt, dict) and is_official_state_dict(ckpt):
        try:
            return PRESETS[OFFICIAL].to_dict(), toolkit_state_dict(ckpt)
        except ValueError as e:
            raise CheckpointError(path, f"an official OETR state dict, but {e}") from e
    if not isinstance(ckpt, dict) or not isinstance(ckpt.get("oetr_config"), dict):
        found = sorted(map(str, ckpt)) if isinstance(ckpt, dict) else type(ckpt).__name__
        raise CheckpointError(path, f"not an OETR checkpoint (no 'oetr_config' dict; found {found})")
    state = ckpt.get("state_dict")
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(path, "not an OETR checkpoint (no 'state_dict' of tensors)")
    if any(k.startswith(LIGHTNING_PREFIX) for k in state):
        state = {k[len(LIGHTNING_PREFIX) :]: v for k, v in state.items() if k.startswith(LIGHTNING_PREFIX)}
    return ckpt["oetr_config"], state


def _check_archive(path: Path) -> None:
    """Refuse a file that is not a zip archive of uncompressed entries fitting in the file (what
    ``torch.save`` writes): ``torch.load`` allocates what the entries declare."""
    problem = "not a PyTorch checkpoint"
    try:
        with zipfile.ZipFile(path) as archive:
            entries = archive.infolist()
    except (zipfile.BadZipFile, OSError) as e:
        raise CheckpointError(path, f"{problem} (not a zip archive, as torch.save writes: {e})") from e
    if any(e.compress_type != zipfile.ZIP_STORED for e in entries):
        raise CheckpointError(path, f"{problem} (compressed entries: torch.save stores them uncompressed)")
    if sum(e.file_size for e in entries) > path.stat().st_size:
        raise CheckpointError(path, f"{problem} (its entries declare more bytes than the file holds)")


def checkpoint_config(path: str | Path, config: dict) -> OETRConfig:
    """The :class:`OETRConfig` stored in checkpoint ``path`` (fields it lacks take the ``paper`` defaults).

    Raises:
        CheckpointError: unknown fields, or values of the wrong type or out of bounds.
    """
    try:
        return OETRConfig.from_dict(config)
    except (TypeError, ValueError) as e:
        raise CheckpointError(path, f"bad 'oetr_config': {e}") from e


def check_weights(skeleton: nn.Module, state: dict[str, torch.Tensor], path: str | Path) -> None:
    """Check ``state`` against ``skeleton``, the network of the checkpoint's config (on the ``meta``
    device: only its shapes and dtypes are read): its size, the keys, every tensor's shape and kind, and
    that floating-point weights are finite (in that order: a tensor is only read once its shape fits).

    Raises:
        CheckpointError: what is wrong, naming ``path`` and the first offending key.
    """
    expected = skeleton.state_dict()
    count = sum(t.numel() for t in expected.values())
    if count > MAX_PARAMETERS:
        raise CheckpointError(
            path, f"bad 'oetr_config': a network of {count:,} parameters, above the limit of {MAX_PARAMETERS:,}"
        )
    missing, unexpected = expected.keys() - state.keys(), state.keys() - expected.keys()
    if missing or unexpected:
        named = getattr(state, "original", {})
        missing, unexpected = {named.get(k, k) for k in missing}, {named.get(k, k) for k in unexpected}
        raise CheckpointError(
            path,
            f"weights do not fit the config (missing {sorted(missing)[:3]}, unexpected {sorted(unexpected)[:3]})",
        )
    named = getattr(state, "original", {})  # keys renamed on reading: messages name the file's own
    for key, want in expected.items():
        got, name = state[key], named.get(key, key)
        if got.shape != want.shape:
            raise CheckpointError(
                path, f"weights do not fit the config: {name} is {list(got.shape)}, the network's is {list(want.shape)}"
            )
        if got.layout != torch.strided or got.dtype.is_floating_point != want.dtype.is_floating_point:
            raise CheckpointError(
                path, f"weights do not fit the config: {name} is a {got.layout} {got.dtype} tensor, not {want.dtype}"
            )
        if got.dtype.is_floating_point and not bool(torch.isfinite(got).all()):
            raise CheckpointError(path, f"weights hold NaN or infinite values ({name})")


def load_weights(model: nn.Module, state: dict[str, torch.Tensor], path: str | Path) -> None:
    """Load ``state``, checked by :func:`check_weights`, into ``model`` strictly.

    Raises:
        CheckpointError: what ``load_state_dict`` still refuses (``path`` names the file).
    """
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        raise CheckpointError(path, f"weights do not fit the config: {e}") from e
