"""launch.sh's line of progress: once a second on a terminal (sim time, missed periods, latency
p99, safety state, from /diagnostics), nothing when the output is not a terminal.

ROS domain id 95 is this file's.
"""

from __future__ import annotations

import os
import pty
import re
import select
import subprocess
import sys
import time
from pathlib import Path

from stack_common.launch_progress import TrialProgress, safety_state
from tests.rig_helpers import leg_lost_naming_why

ROOT = Path(__file__).resolve().parent.parent
LAUNCH = ROOT / "ros2_ws" / "launch.sh"

SIM = {"sim_time_s": "12.345000", "missed_periods": "3", "state_to_command_latency_p99_us": "411.5",
       "mode": "realtime"}


def test_the_line_shows_sim_time_misses_latency_and_safety():
    line = TrialProgress()
    assert "waiting for the plant" in line.line()
    line.update("sim_node", "running", SIM)
    line.update("controller_node", "running", {"zero_effort": "false"})
    assert line.line() == "launch.sh: t 12.3 s, missed 3, latency p99 412 us, safety ok"


def test_no_latency_yet_is_a_dash_not_nan():
    line = TrialProgress()
    line.update("sim_node", "running", {**SIM, "state_to_command_latency_p99_us": "nan"})
    assert "latency p99 -," in line.line()


def test_the_safety_state_is_the_bridges_or_the_controllers():
    bridge = {**SIM, "output": "ok", "latched_fault": "none", "rig_stale": "false"}
    assert safety_state(bridge, {}) == "ok"
    assert safety_state({**bridge, "latched_fault": "q1 0.3 m beyond 0.15"}, {}) == \
        "FAULT latched: q1 0.3 m beyond 0.15"
    assert safety_state({**bridge, "output": "watchdog"}, {}) == "watchdog: safe effort"
    assert safety_state({**bridge, "rig_stale": "true"}, {}) == "rig silent"
    assert safety_state(SIM, {"zero_effort": "true", "message": "no valid state"}) == \
        "controller zero effort (no valid state)"


def test_a_plant_that_is_not_running_says_so():
    line = TrialProgress()
    line.update("hardware_bridge", "waiting for the controller", {**SIM, "output": "no_command"})
    assert line.line().endswith("safety holding, no command yet, waiting for the controller")


def test_a_realtime_launch_on_a_terminal_prints_a_line_a_second(tmp_path):
    master, slave = pty.openpty()
    env = {**os.environ, "PYTHON": sys.executable}
    args = ["--mode", "realtime", "--duration", "4", "--domain-id", "95", "--bag", str(tmp_path / "bag")]
    proc = subprocess.Popen(["bash", str(LAUNCH), *args], stdin=subprocess.DEVNULL, stdout=slave,
                            stderr=slave, env=env, cwd=ROOT)
    os.close(slave)
    chunks = []
    deadline = time.monotonic() + 240
    try:
        while time.monotonic() < deadline:
            ready, _, _ = select.select([master], [], [], 1.0)
            if ready:
                try:
                    data = os.read(master, 4096)
                except OSError:  # the terminal closed: the launch ended
                    break
                if not data:
                    break
                chunks.append(data)
            elif proc.poll() is not None:
                break
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
        os.close(master)
    text = b"".join(chunks).decode(errors="replace")
    # (the line is what is tested: a leg lost to a machine stall, said so, still shows it)
    assert proc.returncode == 0 or leg_lost_naming_why(proc.returncode, text), text
    lines = re.findall(r"launch\.sh: t (\d+\.\d) s, missed (\d+), latency p99 (\d+) us, safety [^\r\n]+",
                       text)
    times = sorted({float(t) for t, _, _ in lines})
    assert len(times) >= 2 and times[-1] >= 3.0, text  # rewritten as the trial runs
    assert "\r" in text and "steps 4000 (realtime)" in text
