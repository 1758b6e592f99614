"""An ``oetr.pth`` as the official OETR code saves it (random weights, the official layout), made with
bench/official_oetr.py (the official network written from its source) and bench/official_layout.py."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import torch

BENCH = Path(__file__).resolve().parents[1] / "bench"


def bench_module(name: str):
    """``bench/<name>.py`` as a module (bench/ is no package)."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def official_reference(seed: int = 0) -> torch.nn.Module:
    """The official forward with random weights and BatchNorm statistics, in eval mode."""
    torch.manual_seed(seed)
    return bench_module("official_layout").randomized(bench_module("official_oetr").OfficialOETR(), seed).eval()


def write_official_checkpoint(path: Path, model: torch.nn.Module | None = None, prefix: str = "") -> Path:
    """Save ``model``'s (default: :func:`official_reference`'s) state dict at ``path`` as the official code does."""
    model = model or official_reference()
    torch.save(bench_module("official_layout").official_state_dict(model.state_dict(), prefix), path)
    return path
