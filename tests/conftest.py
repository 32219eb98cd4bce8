"""Shared fixtures: the bundled CSU gait is fitted once per session."""

from __future__ import annotations

import pytest

from prosthesis_core.gait import GaitReference
from prosthesis_core.gait import csu_gait as _csu_gait


@pytest.fixture(scope="session")
def csu_gait() -> GaitReference:
    """The default desired gait (CSU treadmill data, Fourier fit)."""
    return _csu_gait()
