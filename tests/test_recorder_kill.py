"""kill -9 of the recorder in the middle of a launch.sh trial, then `recorder repair`.

launch.sh must fail naming the recorder and say how to repair; the repaired bag opens in
the ``mcap`` reader (summary, indexes, CRCs), in ``rosbags`` (every message decoded) and
in the analysis reader, with no warning, and holds at least every message the
metadata.yaml rewritten at each flush declared on disk just before the kill (about 2.5 s
into the trial), /joint_states from sample 0 on, in order. How much the kill costs in
time (the flush period's bound) is a figure, not a test: ``benchmarks/bench_recorder.py
--kills N``.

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
from stack_contract.names import JOINT_STATES
from tests.ros_helpers import processes_on_domain

pytestmark = pytest.mark.processes  # starts the stack's processes (make test-fast skips it)

ROOT = Path(__file__).resolve().parent.parent
LAUNCH = ROOT / "ros2_ws" / "launch.sh"
ENV = {**os.environ, "PYTHON": sys.executable}
RATE_HZ = 1000.0


def flushed(bag: Path) -> dict[str, int]:
    """Messages per topic on disk, as the metadata.yaml rewritten at every flush says."""
    try:
        meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    except (OSError, TypeError, KeyError, yaml.YAMLError):
        return {}
    return {t["topic_metadata"]["name"]: t["message_count"] for t in meta["topics_with_message_count"] or []}


def wait_for(predicate, proc, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert proc.poll() is None, f"launch.sh exited {proc.returncode} before {what}: {proc.communicate()}"
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


@pytest.mark.parametrize("mode, duration_s, domain", [("realtime", 30, 160), ("lockstep", 60, 161)])
def test_a_recorder_killed_mid_trial_leaves_a_bag_repair_finishes(tmp_path, mode, duration_s, domain):
    bag = tmp_path / "bag"
    proc = subprocess.Popen(["bash", str(LAUNCH), "--mode", mode, "--duration", str(duration_s),
                             "--domain-id", str(domain), "--bag", str(bag)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV, cwd=ROOT)
    try:
        # Sample 0 waits for the controller's first answer; past 100 samples the trial runs.
        wait_for(lambda: flushed(bag).get(JOINT_STATES, 0) > 100, proc, 120,
                 "the trial's first samples on disk")
        time.sleep(2.5)
        (recorder,) = processes_on_domain(domain, "recorder")
        declared = flushed(bag)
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
        connections = [x for x in reader.connections if x.topic == JOINT_STATES]
        stamps = [reader.deserialize(raw, conn.msgtype).header.stamp
                  for conn, _, raw in reader.messages(connections=connections)]
        decoded = sum(1 for conn, _, raw in reader.messages() if reader.deserialize(raw, conn.msgtype))
    assert decoded == statistics.message_count
    opened = open_bag(bag)
    assert sum(1 for _ in opened.messages()) == statistics.message_count
    assert not opened.truncated and not opened.warnings, opened.warnings

    samples = np.array([round((s.sec + s.nanosec * 1e-9) * RATE_HZ) for s in stamps])
    assert samples[0] == 0 and np.all(np.diff(samples) > 0)  # from sample 0 on, in order
    kept = {topic: len(times) for topic, times in received.items()}
    assert all(kept.get(topic, 0) >= count for topic, count in declared.items()), (kept, declared)
