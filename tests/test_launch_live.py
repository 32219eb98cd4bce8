"""``ros2_ws/launch.sh --live``: a lockstep trial with the live view, watched by a client
speaking the Foxglove WebSocket protocol. The bag must stay complete (the observers never
stand in for the recorder at start-up) and equal the offline run.

ROS domain id 163 is this file's.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from analysis.bag import open_bag
from analysis.trial import analyse
from leg_description.urdf import leg_urdf
from prosthesis_core.closed_loop import ClosedLoopSettings, simulate
from stack_contract import names as n
from stack_contract.samples import joint_state_from_cdr
from tests.foxglove_client import FoxgloveClient

ROOT = Path(__file__).resolve().parent.parent
LAUNCH = ROOT / "ros2_ws" / "launch.sh"
ENV = {**os.environ, "PYTHON": sys.executable}
DURATION_S = 2.0
pytestmark = pytest.mark.processes  # starts the stack's processes (make test-fast skips it)


def watch_launch(bag: Path, *mode: str):
    """launch.sh --live for a DURATION_S trial, watched from start to end by a Foxglove client
    subscribed to the joint states, the URDF and TF: (exit status, output, client, bag)."""
    args = [*mode, "--duration", str(DURATION_S), "--domain-id", "163", "--live", "0", "--bag", str(bag)]
    proc = subprocess.Popen(["bash", str(LAUNCH), *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env=ENV, cwd=ROOT)
    lines = []
    url = None
    for line in proc.stdout:
        lines.append(line)
        match = re.search(r"live view at (ws://[\d.]+:\d+)", line)
        if match:
            url = match[1]
            break
    assert url, "".join(lines) + proc.communicate(timeout=120)[0]
    watched = {}

    def watch() -> None:
        # At the observers' priority: a viewer on these two cores at normal priority takes
        # the recorder's CPU like any other program would (docs/ros2.md).
        os.sched_setscheduler(threading.get_native_id(), os.SCHED_IDLE, os.sched_param(0))
        client = watched["client"] = FoxgloveClient(url)
        client.subscribe(n.JOINT_STATES, "/robot_description", "/tf")
        client.pump_until(lambda: proc.poll() is not None, 300)
        client.close()

    viewer = threading.Thread(target=watch, daemon=True)
    viewer.start()
    rest, _ = proc.communicate(timeout=300)
    viewer.join(timeout=60)
    return proc.returncode, "".join(lines) + rest, watched["client"], bag


@pytest.fixture(scope="module")
def watched(tmp_path_factory):
    """A lockstep trial: the loop and the recorder keep both cores busy throughout."""
    return watch_launch(tmp_path_factory.mktemp("live") / "trial")


@pytest.fixture(scope="module")
def watched_realtime(tmp_path_factory):
    """A realtime trial: the loop leaves most of each period to the observers."""
    return watch_launch(tmp_path_factory.mktemp("live_realtime") / "trial", "--mode", "realtime")


def test_the_trial_passes_and_its_bag_equals_the_offline_run(watched):
    code, out, _, bag = watched
    assert code == 0, out
    trial = analyse(open_bag(bag), plot_points=None)
    offline = simulate(settings=ClosedLoopSettings(duration_s=DURATION_S))
    assert trial.completeness.missing == 0
    np.testing.assert_array_equal(trial.series["x"], offline.x)


def test_the_viewer_gets_the_urdf_and_states_only_newer_each_time_in_lockstep(watched):
    code, out, client, _ = watched
    assert client.count("/robot_description") >= 1
    assert leg_urdf().encode() in client.received.messages["/robot_description"][-1][1]
    # How many states arrive is the observers' share of two busy cores (SCHED_IDLE: none while
    # the loop and the recorder want both, which they may for the whole of a 0.6 s lockstep
    # trial; benchmarks/bench_live.py counts them on a quiet machine), so this checks what holds
    # at any share, none included: each one newer than the last. The realtime trial below
    # checks that they come and show the leg moving.
    ks = [joint_state_from_cdr(p, 1000.0).k for _, p in client.received.messages.get(n.JOINT_STATES, [])]
    assert ks == sorted(set(ks)), out


def test_the_viewer_sees_the_leg_and_its_tf_in_a_realtime_trial(watched_realtime):
    code, out, client, _ = watched_realtime
    assert code == 0, out
    states = [joint_state_from_cdr(p, 1000.0) for _, p in client.received.messages.get(n.JOINT_STATES, [])]
    assert len(states) >= 2, out
    ks = [s.k for s in states]
    assert ks == sorted(set(ks))
    assert not np.array_equal(states[0].q, states[-1].q)
    assert client.count("/tf") >= 1, out


def test_a_taken_port_fails_the_launch_naming_it(tmp_path):
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        args = ["--duration", "1", "--domain-id", "163", "--live", str(port), "--bag", str(tmp_path / "bag")]
        out = subprocess.run(["bash", str(LAUNCH), *args], capture_output=True, text=True, env=ENV, cwd=ROOT,
                             timeout=180)
    assert out.returncode == 1, out.stdout + out.stderr
    assert "the live view did not start" in out.stderr and f"127.0.0.1:{port}" in out.stderr
    assert "Address already in use" in out.stderr and "Traceback" not in out.stderr


@pytest.mark.parametrize("args, message", [
    (["--live", "65536"], "--live PORT must be an integer 0..65535"),
    (["--live", "x"], "--live PORT must be an integer 0..65535"),
])
def test_a_bad_live_port_exits_2_before_anything_starts(args, message):
    out = subprocess.run(["bash", str(LAUNCH), *args], capture_output=True, text=True, env=ENV, cwd=ROOT,
                         timeout=60)
    assert out.returncode == 2 and message in out.stderr and "launch.sh: bag" not in out.stdout
