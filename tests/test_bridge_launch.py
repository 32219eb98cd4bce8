"""``ros2_ws/launch.sh --plant hardware``: the whole stack against the rig emulator, which the
script starts and stops; the bag read back with rosbags; bad options exit 2 before any start."""

from __future__ import annotations

import os
import subprocess

import pytest
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from rig_emulator.process import REPO

pytestmark = pytest.mark.processes  # starts the stack's processes (make test-fast skips it)

LAUNCH = REPO / "ros2_ws" / "launch.sh"


def test_launch_plant_hardware_with_the_emulator(tmp_path):
    bag = tmp_path / "bag"
    stats = tmp_path / "rig.json"
    env = dict(os.environ, RIG_EMULATOR_ARGS=f"--stats {stats}")
    r = subprocess.run(["bash", str(LAUNCH), "--plant", "hardware", "--duration", "1", "--domain-id", "135",
                        "--bag", str(bag)], cwd=REPO, env=env, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "realtime, plant hardware" in r.stdout and "(emulator)" in r.stdout
    assert "rig_emulator: stopped after" in r.stdout  # stopped by the script, its stats written
    assert stats.exists()
    typestore = get_typestore(Stores.ROS2_JAZZY)
    with Reader(bag) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        names = set()
        diag = [c for c in reader.connections if c.topic == "/diagnostics"]
        for con, _, raw in reader.messages(connections=diag):
            names |= {s.name for s in typestore.deserialize_cdr(raw, con.msgtype).status}
    assert counts["/joint_states"] >= 500 and counts["/grf"] == counts["/joint_states"]
    # launch.sh's default --clock-every 10: /clock carries every 10th sample
    assert counts["/clock"] >= counts["/joint_states"] // 10 and counts["/effort_controller/commands"] > 0
    assert {"hardware_bridge", "controller_node"} <= names


@pytest.mark.parametrize("args,message", [
    (["--plant", "hardware", "--mode", "lockstep"], "realtime only"),
    (["--plant", "hardware", "--rig", "nohost"], "HOST:PORT"),
    (["--plant", "hardware", "--rig", "h:0"], "HOST:PORT"),
    (["--rig", "emulator"], "--rig needs --plant hardware"),
])
def test_bad_hardware_options_exit_2(args, message):
    r = subprocess.run(["bash", str(LAUNCH), *args], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and message in r.stderr, r.stderr
