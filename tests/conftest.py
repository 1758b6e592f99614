"""Shared fixtures: small synthetic datasets made on the fly, and the optional shared real data."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from datagen.sources.synthetic import SynthConfig, write_synthetic

SHARED_DATA = Path(os.environ.get("OETR_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


@pytest.fixture(scope="session")
def synthetic_root(tmp_path_factory) -> Path:
    """Two small synthetic scenes of five views each (MegaDepth layout), shared by the session."""
    root = tmp_path_factory.mktemp("synthetic")
    write_synthetic(root, SynthConfig(scenes=2, views=5, seed=7, long_side=256, points_per_view=200), progress=False)
    return root


@pytest.fixture
def shared_data() -> Path:
    """``../shared/data``; tests using it are skipped on a clone that does not have it."""
    if not SHARED_DATA.is_dir():
        pytest.skip("../shared/data is not present")
    return SHARED_DATA
