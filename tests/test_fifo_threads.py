"""stack_common.ros_time.set_fifo_priority(whole_process=True): the threads on the message path
(Python's, Fast DDS's shared-memory receivers) go SCHED_FIFO; Fast DDS's housekeeping
threads stay at normal priority, so a spin in one of them cannot starve the machine.
set_fastdds_priority (the composed loop's process): every Fast DDS thread but the flow
controller's goes SCHED_FIFO, Python's threads are left as they are.
The reference node takes its fifo_priority once it starts; a refused priority is one line
saying what it needs, and nothing runs SCHED_FIFO. Runs in a child process
(SCHED_FIFO needs root; the test process keeps its own policy).
ROS domain id 42 is this file's."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.ros_helpers import WITHOUT_SYS_NICE, can_drop_sys_nice

ROOT = Path(__file__).resolve().parent.parent
CHILD_ENV = {**os.environ, "RMW_FASTRTPS_PUBLICATION_MODE": "SYNCHRONOUS",
             "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}

CHILD = r"""
import json, os, sys
import rclpy
from std_msgs.msg import Float64MultiArray
from stack_common.ros_time import set_fastdds_priority, set_fifo_priority

rclpy.init(domain_id=42)
node = rclpy.create_node("fifo_probe")
node.create_publisher(Float64MultiArray, "/probe", 10)
node.create_subscription(Float64MultiArray, "/probe", lambda m: None, 10)
log = lambda text: print(text, file=sys.stderr)
if sys.argv[1] == "whole":
    ok = set_fifo_priority(10, log, whole_process=True)
else:
    ok = set_fastdds_priority(10, log)
policies = {}
for task in os.listdir("/proc/self/task"):
    name = open(f"/proc/self/task/{task}/comm").read().strip()
    fifo = os.sched_getscheduler(int(task)) == os.SCHED_FIFO
    policies.setdefault(name, []).append(fifo)
print(json.dumps({"ok": ok, "main": os.sched_getscheduler(0) == os.SCHED_FIFO, "threads": policies}))
node.destroy_node()
rclpy.try_shutdown()
"""


def can_use_fifo() -> bool:
    try:
        return os.sched_get_priority_max(os.SCHED_FIFO) > 0 and os.geteuid() == 0
    except (AttributeError, OSError):
        return False


@pytest.mark.skipif(not can_use_fifo(), reason="SCHED_FIFO needs root here")
def test_housekeeping_threads_stay_normal_and_the_message_path_goes_fifo():
    out = subprocess.run([sys.executable, "-c", CHILD, "whole"], capture_output=True, text=True, timeout=60,
                         cwd=ROOT, env=CHILD_ENV)
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report["ok"] and report["main"]
    threads = report["threads"]
    receivers = [n for n in threads if n.startswith("dds.shm.") and n[8:].isdigit()]
    housekeeping = [n for n in threads if n.startswith("dds.") and n not in receivers]
    assert receivers and all(all(threads[n]) for n in receivers), threads
    assert any(n.startswith("dds.ev") for n in housekeeping), threads
    assert not any(any(threads[n]) for n in housekeeping), threads
    assert all(threads["python"]), threads  # Python's own threads (executor, loops) are elevated


@pytest.mark.skipif(not can_use_fifo(), reason="SCHED_FIFO needs root here")
def test_the_composed_loops_fastdds_threads_go_fifo_but_the_flow_controller_and_pythons_stay():
    out = subprocess.run([sys.executable, "-c", CHILD, "fastdds"], capture_output=True, text=True,
                         timeout=60, cwd=ROOT, env=CHILD_ENV)
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report["ok"] and not report["main"]
    threads = report["threads"]
    flow = [n for n in threads if n.startswith("dds.asyn.")]
    fastdds = [n for n in threads if n.startswith("dds.") and n not in flow]
    assert flow and not any(any(threads[n]) for n in flow), threads
    assert any(n.startswith("dds.ev") for n in fastdds) and any(n.startswith("dds.shm.") for n in fastdds)
    assert all(all(threads[n]) for n in fastdds), threads
    assert not any(threads["python"]), threads  # the loop's, the observers', the executor's: their own


@pytest.mark.skipif(not can_drop_sys_nice(), reason="needs root and setpriv to take CAP_SYS_NICE away")
@pytest.mark.parametrize("how", ["whole", "fastdds"])
def test_a_refused_priority_is_one_line_naming_what_it_needs_and_every_thread_stays_normal(how):
    out = subprocess.run([*WITHOUT_SYS_NICE, sys.executable, "-c", CHILD, how], capture_output=True,
                         text=True, timeout=60, cwd=ROOT, env=CHILD_ENV)
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert not report["ok"] and not report["main"]
    assert not any(any(fifo) for fifo in report["threads"].values()), report["threads"]
    said = [line for line in out.stderr.splitlines() if "SCHED_FIFO" in line]
    assert said == ["SCHED_FIFO 10 refused (Operation not permitted): it needs root, CAP_SYS_NICE or an "
                    "RLIMIT_RTPRIO of 10; running at normal priority"], out.stderr
    # The probe launch.sh runs first says the same, and exits 1.
    probe = subprocess.run([*WITHOUT_SYS_NICE, sys.executable, "-m", "stack_common.rt_thread", "10"],
                           capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert probe.returncode == 1, probe.stderr
    assert probe.stderr.startswith("SCHED_FIFO 10 refused (Operation not permitted)"), probe.stderr


REFERENCE_CHILD = r"""
import json, os, sys
import rclpy
from rclpy.parameter import Parameter
from reference_node.node import ReferenceNode

rclpy.init(domain_id=42)
node = ReferenceNode(parameter_overrides=[Parameter("fifo_priority", value=int(sys.argv[1]))])
before = os.sched_getscheduler(0) == os.SCHED_FIFO
while not node.started:
    rclpy.spin_once(node, timeout_sec=0.05)
print(json.dumps({"before": before, "fifo": os.sched_getscheduler(0) == os.SCHED_FIFO,
                  "priority": os.sched_getparam(0).sched_priority}))
node.destroy_node()
rclpy.try_shutdown()
"""


@pytest.mark.skipif(not can_use_fifo(), reason="SCHED_FIFO needs root here")
@pytest.mark.parametrize("priority", [7, 0])
def test_the_reference_node_runs_at_its_fifo_priority_from_the_first_sample(priority):
    """launch.sh runs it two below the loop: at normal priority beside the real-time loop it
    fell behind, and samples went without their references."""
    out = subprocess.run([sys.executable, "-c", REFERENCE_CHILD, str(priority)], capture_output=True,
                         text=True, timeout=60, cwd=ROOT, env=CHILD_ENV)
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert not report["before"]  # the start-up (discovery) at normal priority
    assert report["fifo"] == (priority > 0) and report["priority"] == priority, report
