"""Shared fixtures: the bundled CSU gait is fitted once per session; before each test, the
Fast DDS shared-memory files an earlier test's killed processes left are removed (one of
them would hang this test's own in-process participant: stack_common.fastdds_shm)."""

from __future__ import annotations

import pytest

from prosthesis_core.gait import GaitReference
from prosthesis_core.gait import csu_gait as _csu_gait
from stack_common.fastdds_shm import remove_stale


@pytest.fixture(scope="session")
def csu_gait() -> GaitReference:
    """The default desired gait (CSU treadmill data, Fourier fit)."""
    return _csu_gait()


@pytest.fixture(autouse=True)
def _no_dead_shared_memory_ports() -> None:
    remove_stale()
