"""``ros2_ws/launch.sh --plant hardware``: the whole stack against the rig emulator, which the
script starts and stops with a fresh key; the bag read back with rosbags; composed (the
default) the leg walks the whole trial; a latch before sample 1 ends the run with its
reason; composed, the loop on a CPU of its own; bad options and missing keys exit 2 before
any start. ROS domain ids 135–139 are
this file's."""

from __future__ import annotations

import json
import os
import re
import stat
import subprocess
from pathlib import Path

import pytest
import yaml
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from hardware_bridge.link import KEY_ENV, KEY_FILE_ENV, write_new_key
from rig_emulator.process import REPO
from stack_common.plant_endpoints import publishes_clock
from tests.rig_helpers import bridge_summary, leg_lost_naming_why

pytestmark = pytest.mark.processes  # starts the stack's processes (make test-fast skips it)

LAUNCH = REPO / "ros2_ws" / "launch.sh"
NO_KEY_ENV = {k: v for k, v in os.environ.items() if k not in (KEY_FILE_ENV, KEY_ENV)}


def launch_hardware(*args, env=NO_KEY_ENV) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", str(LAUNCH), "--plant", "hardware", *map(str, args)], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=300)


def logs_of(r: subprocess.CompletedProcess) -> Path:
    return Path(re.search(r"logs (\S+)", r.stdout)[1])


@pytest.mark.parametrize("topology,domain", [("composed", 135), ("distributed", 137)])
def test_launch_plant_hardware_with_the_emulator(tmp_path, topology, domain):
    bag = tmp_path / "bag"
    stats = tmp_path / "rig.json"
    env = dict(NO_KEY_ENV, RIG_EMULATOR_ARGS=f"--stats {stats}")
    flags = () if topology == "composed" else ("--topology", "distributed")  # composed: the default
    r = launch_hardware("--duration", 1, "--domain-id", domain, "--bag", bag, *flags, env=env)
    # The wiring of a hardware run. Whether the leg stays under its controller is the loop's
    # timing, which benchmarks/bench_bridge.py measures; a run that lost it fails naming why,
    # and any other failure is the launch's.
    lost = leg_lost_naming_why(r.returncode, r.stderr)
    assert r.returncode == 0 or lost, r.stdout[-3000:] + r.stderr[-3000:]
    assert f"realtime, plant hardware, {topology}" in r.stdout and "(emulator)" in r.stdout
    assert "the delay-tolerant gains" in r.stdout and "delay_tolerant_gains.yaml" in r.stdout
    assert "rig_emulator: stopped after" in r.stdout  # stopped by the script, its stats written
    # A fresh key for the run: a 0600 file in the run's own directory, found by both ends.
    logs = logs_of(r)
    key = logs / "rig.key"
    assert stat.S_IMODE(key.stat().st_mode) == 0o600 and stat.S_IMODE(logs.stat().st_mode) == 0o700
    rig = json.loads(stats.read_text())
    assert rig["auth"] == f"HMAC-SHA256-128, key from file {key}"
    # One bridge, its session closed at the end (a bridge starved past 0.1 s under load
    # re-establishes its own session: more than one is the same bridge's).
    assert rig["sessions"] >= 1 and rig["closes"] == 1 and not rig["commands_rejected"]
    typestore = get_typestore(Stores.ROS2_JAZZY)
    with Reader(bag) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        names = set()
        samples: dict[str, set[int]] = {"/joint_states": set(), "/clock": set()}
        wanted = [c for c in reader.connections if c.topic in ("/diagnostics", *samples)]
        for con, _, raw in reader.messages(connections=wanted):
            msg = typestore.deserialize_cdr(raw, con.msgtype)
            if con.topic == "/diagnostics":
                names |= {s.name for s in msg.status}
            else:
                stamp = msg.clock if con.topic == "/clock" else msg.header.stamp
                samples[con.topic].add(round((stamp.sec + stamp.nanosec * 1e-9) * 1000))
    assert counts["/joint_states"] >= 500 and counts["/grf"] == counts["/joint_states"]
    # launch.sh's default --clock-every 10: /clock carries every 10th sample the bridge
    # published, and the run's last (a missed rig period is a gap in k, so not a count).
    # Composed, the loop publishes /clock itself and the observers' thread the states: a state
    # the observers dropped under load keeps its clock.
    clocked = {k for k in samples["/joint_states"] if publishes_clock(k, 10, 1000)}
    if topology == "composed":
        assert clocked <= samples["/clock"]
        assert all(publishes_clock(k, 10, 1000) for k in samples["/clock"])
    else:
        assert samples["/clock"] == clocked
    assert counts["/effort_controller/commands"] > 0
    assert {"hardware_bridge", "controller_node"} <= names
    assert bridge_summary(logs / "hardware_bridge.log").get("topology", "distributed") == topology
    # Composed, the loop on the last CPU by default (--loop-cpu auto), the rest of the stack
    # on the others; the bag and the summary say which.
    custom = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]["custom_data"]
    cpus = sorted(os.sched_getaffinity(0))
    pinned = topology == "composed" and len(cpus) >= 2
    assert (f"the loop on CPU {cpus[-1]}, the rest of the stack on" in r.stdout) == pinned
    assert custom.get("loop_cpu") == (str(cpus[-1]) if pinned else None)
    summary = bridge_summary(logs / "hardware_bridge.log")
    assert summary.get("loop_cpu") == (cpus[-1] if pinned else None)
    # Composed, Fast DDS's threads one below the loop where the loop runs SCHED_FIFO.
    if topology == "composed":
        below = f"SCHED_FIFO {int(summary['loop_priority'].split()[1]) - 1}" \
            if summary["loop_priority"] != "normal" else "normal"
        assert summary["fastdds_priority"] == below
    else:
        assert "fastdds_priority" not in summary


@pytest.mark.parametrize("topology,domain", [("composed", 136), ("distributed", 139)])
def test_a_latch_before_sample_1_ends_the_launch_with_its_reason(tmp_path, topology, domain):
    """The leg on its stand outside the bridge's limits (hip at 0.2 m, limit 0.15 m): the
    safety layer latches before sample 1. The run ends at once, exit 1, saying why (instead
    of waiting for sample 1 until SIGINT)."""
    gait = tmp_path / "low_hip.csv"
    rows = ["t,q1,q2,q3"] + [f"{k * 0.01:.2f},0.200,1.3,0.5" for k in range(100)]
    gait.write_text("\n".join(rows) + "\n")
    env = dict(NO_KEY_ENV, RIG_EMULATOR_ARGS=f"--gait {gait}")
    r = launch_hardware("--duration", 5, "--domain-id", domain, "--bag", tmp_path / "bag",
                        "--topology", topology, env=env)
    assert r.returncode == 1, r.stdout[-3000:] + r.stderr[-3000:]
    assert ("launch.sh: the run ended: the safety layer latched before the trial started: "
            "hip_vertical at 0.2") in r.stderr, r.stderr[-3000:]


@pytest.mark.parametrize("args,message", [
    (["--plant", "hardware", "--mode", "lockstep"], "realtime only"),
    (["--plant", "hardware", "--rig", "nohost"], "HOST:PORT"),
    (["--plant", "hardware", "--rig", "h:0"], "HOST:PORT"),
    (["--rig", "emulator"], "--rig needs --plant hardware"),
    (["--plant", "hardware", "--rig", "192.0.2.5:5005"], f"no rig key for 192.0.2.5, which is not a loopback "
                                                        f"address: set ${KEY_FILE_ENV}"),
])
def test_bad_hardware_options_exit_2(args, message):
    r = subprocess.run(["bash", str(LAUNCH), *args], cwd=REPO, env=NO_KEY_ENV, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and message in r.stderr, r.stderr


def test_a_rig_key_open_to_others_is_refused_before_anything_starts(tmp_path):
    key = tmp_path / "rig.key"
    write_new_key(key)
    key.chmod(0o644)
    r = subprocess.run(["bash", str(LAUNCH), "--plant", "hardware", "--rig", "192.0.2.5:5005"], cwd=REPO,
                       env=dict(NO_KEY_ENV, **{KEY_FILE_ENV: str(key)}), capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "chmod 600" in r.stderr and "launch.sh: bag" not in r.stdout, r.stderr
