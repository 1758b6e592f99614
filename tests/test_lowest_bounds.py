"""``.ci/lowest.txt``, the versions ``make test-lowest`` tests, is pyproject.toml's lower bounds, pin for bound."""

from __future__ import annotations

from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.version import Version

tomllib = pytest.importorskip("tomllib")  # Python 3.11+

ROOT = Path(__file__).resolve().parents[1]
UNTESTED = {"torch"}  # the CPU wheel of make setup only (see .ci/lowest.txt)


def _lower_bounds() -> dict[str, Version]:
    dependencies = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    bounds = {}
    for line in dependencies:
        requirement = Requirement(line)
        lower = [Version(s.version) for s in requirement.specifier if s.operator == ">="]
        assert len(lower) == 1, f"{line}: one lower bound (>=) expected"
        bounds[requirement.name.lower()] = lower[0]
    return bounds


def _pins() -> dict[str, Version]:
    pins = {}
    for line in (ROOT / ".ci" / "lowest.txt").read_text().splitlines():
        line = line.split("#")[0].strip()
        if line:
            name, _, version = line.partition("==")
            assert version, f".ci/lowest.txt: {line!r} is not NAME==VERSION"
            pins[name.strip().lower()] = Version(version.strip())
    return pins


def test_lowest_pins_every_dependency_at_its_lower_bound():
    bounds, pins = _lower_bounds(), _pins()
    assert set(pins) == set(bounds) - UNTESTED
    for name, pin in pins.items():
        bound = bounds[name]
        # The pin is the bound's own release: 4.8 -> 4.8.0.76, 6 -> 6.0, 0.2.109 -> 0.2.109.
        head = pin.release[: len(bound.release)] + (0,) * max(0, len(bound.release) - len(pin.release))
        assert pin >= bound and head == bound.release, f"{name}: .ci/lowest.txt pins {pin}, pyproject says >={bound}"
