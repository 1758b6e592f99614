"""Shared fixtures: small synthetic datasets made on the fly, and the optional shared real data."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from datagen.synth.generate import SynthSettings, write_synthetic

SHARED_DATA = Path(os.environ.get("OETR_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


@pytest.fixture(scope="session")
def synthetic_root(tmp_path_factory) -> Path:
    """Two small synthetic scenes of five views each (MegaDepth layout), shared by the session."""
    root = tmp_path_factory.mktemp("synthetic")
    write_synthetic(root, SynthSettings(scenes=2, views=5, seed=7, long_side=256, points_per_view=200), progress=False)
    return root


@pytest.fixture
def shared_data() -> Path:
    """``../shared/data``; tests using it are skipped on a clone that does not have it."""
    if not SHARED_DATA.is_dir():
        pytest.skip("../shared/data is not present")
    return SHARED_DATA


@pytest.fixture(autouse=True)
def one_torch_thread():
    """``pytest -n 2`` runs two tests on two cores: one torch thread each, or they slow each other down."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
