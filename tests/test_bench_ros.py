"""benchmarks/bench_ros.py's reading of a launch that ended early (pure: no launch)."""

from __future__ import annotations

from benchmarks.bench_ros import _why_it_ended

ENDED = """launch.sh: realtime, plant sim, distributed, 60.0 s
[ERROR] [sim_node]: the leg left the contract's bounds at sample 10310
launch.sh: error: sim_node exited with status 1 before the run ended; its log:
launch.sh: the run ended: the leg left the contract's bounds at sample 10310 (t = 10.310 s)
launch.sh: FAILED: sim_node died
"""


def test_the_reason_is_launch_sh_s_run_ended_line():
    assert _why_it_ended(ENDED, 1) == "the leg left the contract's bounds at sample 10310 (t = 10.310 s)"


def test_without_it_the_last_error_and_without_that_the_exit_code():
    only_error = "launch.sh: error: recorder exited with status 2\nlaunch.sh: error: the bag is incomplete\n"
    assert _why_it_ended(only_error, 1) == "error: the bag is incomplete"
    assert _why_it_ended("Traceback (most recent call last):\n", 3) == "exit 3"
