"""Shared pytest fixtures."""

from __future__ import annotations

from pathlib import Path

import pytest
from plant_helpers import SCENARIOS


@pytest.fixture(scope="session")
def scenario_dir() -> Path:
    """The repository's scenarios/ folder."""
    return SCENARIOS
