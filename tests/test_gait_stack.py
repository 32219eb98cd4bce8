"""A user's gait file through the ROS stack (``ros2_ws/launch.sh``): the lockstep bag equals
``tuner evaluate`` with the same file bit for bit, the reference published is the core's
function of time, and the launch, the reference node's log and ``analysis report`` say where
the reference came from. Run under ``isolated``. ROS domain ids 90–93 are this file's.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from prosthesis_core.closed_loop import ClosedLoopSettings, simulate
from prosthesis_core.gait import load_gait
from stack_contract.names import JOINT_STATES, REFERENCE  # the bag's (root) names
from tests.gait_files import STRIDE_HZ, write_function
from tests.rig_helpers import leg_lost_naming_why

ROOT = Path(__file__).resolve().parent.parent
LAUNCH = ROOT / "ros2_ws" / "launch.sh"
ENV = {**os.environ, "PYTHON": sys.executable}
pytestmark = pytest.mark.processes  # starts the stack's processes (make test-fast skips it)


def launch(*args, timeout=300, leg_may_be_lost=False):
    proc = subprocess.run(["bash", str(LAUNCH), *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env=ENV, cwd=ROOT)
    ok = proc.returncode == 0 or (leg_may_be_lost and leg_lost_naming_why(proc.returncode, proc.stderr))
    assert ok, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


def stamp_k(stamp) -> int:
    return (stamp.sec * 10**9 + stamp.nanosec) // 10**6


def read_states_and_references(bag: Path):
    states, refs = {}, {}
    with AnyReader([bag]) as reader:
        wanted = [x for x in reader.connections if x.topic in (JOINT_STATES, REFERENCE)]
        assert len(wanted) == 2, [x.topic for x in reader.connections]
        for conn, _, raw in reader.messages(connections=wanted):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == JOINT_STATES:
                states[stamp_k(msg.header.stamp)] = np.concatenate([msg.position, msg.velocity])
            else:
                p = msg.points[0]
                refs[stamp_k(msg.header.stamp)] = np.concatenate([p.positions, p.velocities, p.accelerations])
    return states, refs


def node_log(stdout: str, name: str) -> str:
    logs = re.search(r"logs (\S+)", stdout)[1]
    return (Path(logs) / f"{name}.log").read_text()


@pytest.fixture(scope="module")
def lab_file(tmp_path_factory):
    """1.3 s of the known gait-like function at 1 kHz with dq (not the bundled gait)."""
    return write_function(tmp_path_factory.mktemp("gait") / "lab.csv", np.arange(1301) / 1000.0, "q,dq")


def test_lockstep_bag_with_a_file_followed_as_given_equals_tuner_evaluate(lab_file, tmp_path):
    bag = tmp_path / "bag"
    out = launch("--duration", "1", "--gait", lab_file, "--domain-id", 90, "--bag", bag)
    gait = load_gait(lab_file, last_sample_s=0.999)
    assert f"launch.sh: gait: {gait.provenance.describe()}" in out.stdout
    assert f"gait: {gait.provenance.describe()}" in node_log(out.stdout, "reference_node")
    states, refs = read_states_and_references(bag)
    offline = simulate(settings=ClosedLoopSettings(duration_s=1.0), gait=gait)
    assert sorted(states) == list(range(1000))
    np.testing.assert_array_equal(np.array([states[k] for k in range(1000)]), offline.x)
    np.testing.assert_array_equal(np.array([refs[k] for k in range(1000)]), offline.reference)
    # published up to the file's last row (1.3 s), never beyond it
    assert max(refs) <= 1300 and min(refs) == 0
    proc = subprocess.run([sys.executable, "-m", "tuner", "evaluate", "--json", "--duration", "1",
                           "--gait", str(lab_file)], capture_output=True, text=True, timeout=120, cwd=ROOT)
    want = json.loads(proc.stdout)
    report = subprocess.run([sys.executable, "-m", "analysis", "report", str(bag), "--json"],
                            capture_output=True, text=True, timeout=120, cwd=ROOT)
    got = json.loads(report.stdout)
    assert set(got) == set(want) and got["gait"] == want["gait"]
    for key in ("CostE", "CostU", "Cost"):
        assert got[key] == pytest.approx(want[key], rel=1e-9), key


def test_composed_stack_with_a_looped_file_equals_tuner_evaluate(tmp_path):
    """2.5 strides at their stride period (--gait-period), all nodes in one process."""
    path = write_function(tmp_path / "strides.csv", np.arange(2778) / 1000.0, "q")
    period = 1.0 / STRIDE_HZ
    bag = tmp_path / "bag"
    out = launch("--duration", "0.5", "--topology", "single-process", "--gait", path,
                 "--gait-period", repr(period), "--domain-id", 91, "--bag", bag)
    gait = load_gait(path, period_s=period, last_sample_s=0.499)
    assert gait.provenance.looped and "looped, period" in out.stdout
    states, refs = read_states_and_references(bag)
    offline = simulate(settings=ClosedLoopSettings(duration_s=0.5), gait=gait)
    np.testing.assert_array_equal(np.array([states[k] for k in range(500)]), offline.x)
    np.testing.assert_array_equal(np.array([refs[k] for k in range(500)]), offline.reference)


def test_the_rig_emulator_starts_on_the_same_reference(lab_file, tmp_path):
    """--plant hardware: the emulator takes x0 from the file by the same rules (followed as
    given for the trial, which a loop of this non-closing file would refuse)."""
    out = launch("--plant", "hardware", "--duration", "0.5", "--gait", lab_file, "--domain-id", 92,
                 "--bag", tmp_path / "bag", leg_may_be_lost=True)  # the start is checked, not the walk
    gait = load_gait(lab_file, last_sample_s=0.499)
    assert f"x0 on the gait: {gait.provenance.describe()}" in node_log(out.stdout, "rig_emulator")
