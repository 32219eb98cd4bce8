"""kill -9 of the recorder in the middle of a launch.sh trial, then `recorder repair`.

launch.sh must fail naming the recorder and say how to repair; the repaired bag opens in
the ``mcap`` reader (summary, indexes, CRCs), in ``rosbags`` (every message decoded) and
in the analysis reader, with no warning; it holds every sample from 0 on, without a
hole, up to within the recorder's flush period of the kill (about 2.5 s into the
trial, which the metadata.yaml rewritten at every flush shows). The allowance over the
period is for the recorder's own scheduling: it runs niced on two shared cores.

ROS domain ids 160–161 are this file's.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader

from analysis.bag import open_bag
from recorder.bag import FLUSH_PERIOD_S
from stack_common import contract as c
from tests.ros_helpers import processes_on_domain

pytestmark = pytest.mark.processes  # starts the stack's processes (make test-fast skips it)

ROOT = Path(__file__).resolve().parent.parent
LAUNCH = ROOT / "ros2_ws" / "launch.sh"
ENV = {**os.environ, "PYTHON": sys.executable}
SCHEDULING_ALLOWANCE_S = 0.3
RATE_HZ = 1000.0


def samples_flushed(bag: Path) -> int:
    """/joint_states messages on disk, as the metadata.yaml rewritten at every flush says."""
    try:
        meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    except (OSError, TypeError, KeyError, yaml.YAMLError):
        return 0
    return sum(t["message_count"] for t in meta["topics_with_message_count"] or []
               if t["topic_metadata"]["name"] == c.JOINT_STATES)


def wait_for(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


@pytest.mark.parametrize("mode, duration_s, domain", [("realtime", 8, 160), ("lockstep", 20, 161)])
def test_a_recorder_killed_mid_trial_leaves_a_bag_repair_finishes(tmp_path, mode, duration_s, domain):
    bag = tmp_path / "bag"
    proc = subprocess.Popen(["bash", str(LAUNCH), "--mode", mode, "--duration", str(duration_s),
                             "--domain-id", str(domain), "--bag", str(bag)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV, cwd=ROOT)
    try:
        # Sample 0 waits for the controller's first answer; past 100 samples the trial runs.
        wait_for(lambda: samples_flushed(bag) > 100, 120, "the trial's first samples on disk")
        time.sleep(2.5)
        (recorder,) = processes_on_domain(domain, "recorder")
        killed_ns = time.time_ns()
        os.kill(recorder, signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 1, stdout + stderr
    assert "recorder exited with status" in stderr and "FAILED: recorder died" in stderr
    assert f"did not finish the bag {bag}" in stderr and "recorder repair" in stderr

    mcap_file = bag / "bag_0.mcap"
    repair = subprocess.run([sys.executable, "-m", "recorder", "repair", str(bag)], capture_output=True,
                            text=True, cwd=ROOT, timeout=120)
    assert repair.returncode == 0 and repair.stdout.startswith(f"repaired {bag}"), repair.stderr

    with mcap_file.open("rb") as f:
        reader = make_reader(f, validate_crcs=True)
        statistics = reader.get_summary().statistics
        received = {}
        for _, channel, message in reader.iter_messages(log_time_order=False):
            received.setdefault(channel.topic, []).append(message.log_time)
    assert statistics.message_count == sum(len(v) for v in received.values())
    with AnyReader([bag]) as reader:
        connections = [x for x in reader.connections if x.topic == c.JOINT_STATES]
        stamps = [reader.deserialize(raw, conn.msgtype).header.stamp
                  for conn, _, raw in reader.messages(connections=connections)]
        decoded = sum(1 for conn, _, raw in reader.messages() if reader.deserialize(raw, conn.msgtype))
    assert decoded == statistics.message_count
    opened = open_bag(bag)
    assert sum(1 for _ in opened.messages()) == statistics.message_count
    assert not opened.truncated and not opened.warnings, opened.warnings

    samples = np.array([round((s.sec + s.nanosec * 1e-9) * RATE_HZ) for s in stamps])
    assert samples.tolist() == list(range(len(samples)))  # every sample from 0, no hole
    newest = max(max(times) for times in received.values())
    lost_s = (killed_ns - newest) / 1e9
    # The rate the samples came in just before the kill, to count the ones lost.
    joint = np.array(received[c.JOINT_STATES])
    recent = joint[joint > joint[-1] - 500_000_000]
    per_s = (len(recent) - 1) / ((recent[-1] - recent[0]) / 1e9)
    sent = len(samples) + per_s * max(lost_s, 0.0)
    print(f"{mode}: killed at about sample {sent:.0f}; {len(samples)} samples kept "
          f"({len(samples) / sent:.1%}); "
          f"the newest message on disk was received {lost_s * 1e3:.0f} ms before the kill "
          f"(bound {FLUSH_PERIOD_S * 1e3:.0f} ms + a drain period), at {per_s:.0f} samples/s")
    assert len(samples) > 1000
    assert lost_s <= FLUSH_PERIOD_S + SCHEDULING_ALLOWANCE_S
