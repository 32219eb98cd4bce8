"""The bridge node's wiring, in-process (private context, own domain), the test playing the rig
over loopback: what reaches the rig for good, bad, missing and out-of-limit commands, the
latched position fault and its reset service, and bad parameters refused before start."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rig_helpers import INSIDE, FakeRig
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from std_srvs.srv import Trigger

from hardware_bridge import protocol as P
from hardware_bridge.link import KEY_ENV, KEY_FILE_ENV
from hardware_bridge.node import HardwareBridge
from rig_emulator.process import REPO
from stack_common import contract as c
from stack_common.conversions import command_msg

pytestmark = pytest.mark.processes  # starts the stack's processes (make test-fast skips it)

OUTSIDE = (0.0, 2.6, 0.3)  # thigh beyond 2.4 rad


@pytest.fixture
def bridge():
    rig = FakeRig()
    context = Context()
    rclpy.init(context=context, domain_id=140)
    node = HardwareBridge(context=context, parameter_overrides=[
        Parameter("rig_port", value=rig.port), Parameter("wait_for_subscribers", value=0),
        Parameter("safety.effort_limit", value=[100.0, 10.0, 10.0])])
    test = rclpy.create_node("bridge_test", context=context)
    pub = test.create_publisher(Float64MultiArray, c.COMMANDS, c.COMMAND_QOS)
    diags: list = []
    test.create_subscription(DiagnosticArray, c.DIAGNOSTICS, diags.append, c.DIAGNOSTICS_QOS)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    executor.add_node(test)

    def spin(seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.01)

    spin(0.3)
    yield node, rig, pub, test, spin, diags
    executor.shutdown()
    node.destroy_node()
    test.destroy_node()
    rclpy.shutdown(context=context)
    rig.close()


def _status(diags) -> dict:
    for msg in reversed(diags):
        for s in msg.status:
            if s.name == "hardware_bridge":
                return {kv.key: kv.value for kv in s.values}
    return {}


def test_commands_pass_clamped_and_bad_ones_never_reach_the_rig(bridge):
    node, rig, pub, _, spin, diags = bridge
    assert node.sock.getsockname()[0] == "127.0.0.1"  # the interface that routes to the rig, not 0.0.0.0
    t0 = time.monotonic()
    pub.publish(command_msg([50.0, -5.0, 2.0]))
    spin(0.05)
    real = [cmd for cmd in rig.since(t0) if not cmd.flags & P.COMMAND_SAFE]
    assert real and real[0].effort == (50.0, -5.0, 2.0)
    t1 = time.monotonic()
    bad = Float64MultiArray(data=[math.nan, 0.0, 0.0])
    bad.layout.dim = [MultiArrayDimension(label="hip_vertical,thigh,knee", size=3, stride=3)]
    # One at a time: the bridge reads commands with history 1 (the newest only).
    for msg in (command_msg([1e3, -1e3, 3.0]), bad, Float64MultiArray(data=[1.0, 2.0]),
                command_msg([1e300, 0.0, 0.0])):
        pub.publish(msg)  # clamped to the limits, non-finite, wrong length, beyond the contract's bound
        spin(0.03)
    sent = rig.since(t1)
    assert any(cmd.effort == (100.0, -10.0, 3.0) for cmd in sent)
    for cmd in rig.since(t0):
        assert all(math.isfinite(v) for v in cmd.effort) and np.all(np.abs(cmd.effort) <= (100.0, 10.0, 10.0))
    spin(0.6)
    st = _status(diags)
    assert st["commands_rejected.non_finite"] == "1" and st["commands_rejected.wrong_length"] == "1"
    assert st["commands_rejected.out_of_range"] == "1"  # never clamped into an effort
    assert st["effort_clamped.hip_vertical"] == "1"


def test_watchdog_holds_the_rig_at_zero_until_a_fresh_command(bridge):
    node, rig, pub, _, spin, diags = bridge
    for _ in range(20):
        pub.publish(command_msg([30.0, 1.0, 1.0]))
        spin(0.002)
    spin(0.1)
    commands = list(rig.commands)
    last = max(t for t, cmd in commands if not cmd.flags & P.COMMAND_SAFE)  # the last real one
    after = [(t, cmd) for t, cmd in commands if t > last]
    zeros = [t for t, cmd in after if cmd.flags & P.COMMAND_SAFE and cmd.effort == (0.0, 0.0, 0.0)]
    assert zeros, "no safe hold reached the rig"
    # Once the watchdog has zeroed the rig, nothing but safe zeros follows until a fresh command.
    # (How soon after the timeout it acts is measured on the rig's own clock in
    # test_bridge_faults.py; here the test shares its process and the GIL with the bridge.)
    for t, cmd in after:
        if t >= min(zeros):
            assert cmd.flags & P.COMMAND_SAFE and cmd.effort == (0.0, 0.0, 0.0), cmd
    spin(0.6)
    st = _status(diags)
    assert int(st["watchdog_trips"]) >= 1 and st["output"] == "watchdog"
    t2 = time.monotonic()
    pub.publish(command_msg([7.0, 0.0, 0.0]))  # a fresh command resumes it
    spin(0.05)
    assert any(cmd.effort == (7.0, 0.0, 0.0) and not cmd.flags & P.COMMAND_SAFE for cmd in rig.since(t2))


def spin_until(spin, predicate, timeout_s: float = 10.0) -> None:
    end = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < end, "timed out"
        spin(0.005)


def start_trial(node, pub, spin, timeout_s: float = 30.0) -> None:
    """Commands until the trial clock runs: the first may go before the bridge's reader has
    matched, or into a session the bridge re-established (start-up then begins again)."""
    end = time.monotonic() + timeout_s
    while node.k < 1:
        assert time.monotonic() < end, "the trial never started"
        pub.publish(command_msg([30.0, 1.0, 1.0]))
        spin(0.01)


def test_position_limit_latches_and_the_reset_service(bridge):
    node, rig, pub, test, spin, diags = bridge
    client = test.create_client(Trigger, "/hardware_bridge/reset_fault")
    start_trial(node, pub, spin)  # (a latch before the trial starts ends the run)
    rig.q = OUTSIDE
    spin_until(spin, lambda: node.safety.latched is not None)
    t0 = time.monotonic()
    for _ in range(10):
        pub.publish(command_msg([30.0, 1.0, 1.0]))
        spin(0.003)
    for cmd in rig.since(t0):
        assert cmd.effort == (0.0, 0.0, 0.0) and cmd.flags & P.COMMAND_SAFE

    def call() -> Trigger.Response:
        future = client.call_async(Trigger.Request())
        end = time.monotonic() + 5.0
        while not future.done() and time.monotonic() < end:
            spin(0.01)
        return future.result()

    assert client.wait_for_service(timeout_sec=5.0)
    refused = call()
    assert not refused.success and "thigh" in refused.message
    rig.q = INSIDE
    spin(0.05)
    rig.q = INSIDE
    ok = call()
    assert ok.success and "cleared" in ok.message
    t1 = time.monotonic()
    pub.publish(command_msg([30.0, 1.0, 1.0]))
    spin(0.05)
    assert any(cmd.effort == (30.0, 1.0, 1.0) for cmd in rig.since(t1))
    spin(0.6)
    st = _status(diags)
    assert st["position_faults"] == "1" and st["fault_resets"] == "1" and st["latched_fault"] == "none"


@pytest.mark.parametrize("param", ["rig_port:=0", "mode:=lockstep", "safety.effort_limit:=[1.0,0.0,1.0]",
                                   "safety.watchdog_mode:=coast", "rig_host:=no.such.host.invalid"])
def test_bad_parameters_exit_2_naming_them(param):
    args = [sys.executable, "-m", "hardware_bridge", "--ros-args", "-p", "rig_port:=5005", "-p", param]
    r = subprocess.run(args, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    name = param.split(":=")[0].split(".")[-1]
    assert name in r.stderr or name.replace("_", " ") in r.stderr, r.stderr


def test_a_latch_before_the_trial_starts_ends_the_run_with_its_reason(bridge):
    """The leg outside its limits before sample 1: nothing will ever be driven, so the run
    ends at once, exit 1, naming the joint (it must not wait for sample 1 for ever)."""
    node, rig, pub, _, spin, diags = bridge
    rig.q = OUTSIDE
    spin_until(spin, node.done.done)
    assert node.done.result() == 1 and node.exit_code == 1
    assert "before the trial started" in node.end_reason and "thigh" in node.end_reason
    assert node.summary()["end_reason"] == node.end_reason
    spin(0.1)
    final = [msg for msg in diags for st in msg.status if st.name == "hardware_bridge"
             and st.message.startswith("finished: the safety layer latched")]
    assert final, "the final /diagnostics status does not say why the run ended"


@pytest.mark.parametrize("params,message", [
    (["rig_host:=192.0.2.7"], "no rig key for 192.0.2.7, which is not a loopback address"),
    (["rig_key_file:=/no/such/rig.key"], "No such file"),
])
def test_a_missing_rig_key_exits_2_before_any_work(params, message):
    env = {k: v for k, v in os.environ.items() if k not in (KEY_FILE_ENV, KEY_ENV)}
    args = [sys.executable, "-m", "hardware_bridge", "--ros-args", "-p", "rig_port:=5005"]
    for p in params:
        args += ["-p", p]
    r = subprocess.run(args, cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and message in r.stderr, r.stderr
    assert "BRIDGE_SUMMARY" not in r.stdout  # it never started
