"""Waiting in a test on a condition another thread makes true, up to a bound."""

from __future__ import annotations

import time


def wait_for(predicate, timeout_s: float = 10.0) -> bool:
    """True as soon as ``predicate()`` is; False if it still is not after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.002)
    return predicate()
