"""stack_common.gc_policy: before its loop a node loads its kernels and freezes the
start-up heap, so full collections inside the loop no longer walk it."""

from __future__ import annotations

import subprocess
import sys

PROBE = """
import gc
import stack_common.gc_policy as policy
from prosthesis_core.controller import controller_step
from prosthesis_core.plant import plant_step
assert gc.get_freeze_count() == 0
assert not controller_step.overloads and not plant_step.overloads
policy.freeze_startup_heap()
frozen = gc.get_freeze_count()
assert frozen > 10_000, frozen  # numpy, numba and the core are in the permanent generation
assert controller_step.overloads and plant_step.overloads  # loaded before the loop, not in it
young = sum(gc.get_count())
gc.collect()
print(frozen, young)
"""


def test_freeze_loads_the_step_kernels_and_freezes_the_heap():
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
