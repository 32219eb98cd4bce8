"""Shared helpers of the tests/test_ros_*.py files: private contexts, bounded spinning, and
test nodes playing the plant and reference (for a controller) or the controller (for a plant)."""

from __future__ import annotations

import contextlib
import os
import shutil
import time
from pathlib import Path

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import WrenchStamped
from rclpy.context import Context
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from trajectory_msgs.msg import JointTrajectory

from prosthesis_core.gait import load_gait
from stack_common import contract as c
from stack_common.conversions import (
    command_from_msg,
    controller_state_from_msg,
    grf_from_msg,
    grf_msg,
    joint_state_from_msg,
    joint_state_msg,
    reference_msg,
)
from stack_common.diagnostics import values_from_status
from stack_common.node_main import make_executor

RATE = 1000.0
# A command's prefix that runs it without CAP_SYS_NICE, so the kernel refuses SCHED_FIFO.
WITHOUT_SYS_NICE = ["setpriv", "--bounding-set=-sys_nice", "--inh-caps=-sys_nice"]


def can_drop_sys_nice() -> bool:
    """Root (the refusal is the capability's, not the user's) and setpriv to drop it."""
    return os.geteuid() == 0 and shutil.which("setpriv") is not None


@contextlib.contextmanager
def ros_context(domain_id: int, args: list[str] | None = None):
    """A private rclpy context on its own domain (ids 10–59 belong to the ROS stack tests);
    ``args``: its command line (``--ros-args`` remaps apply to every node in it)."""
    context = Context()
    rclpy.init(args=args, context=context, domain_id=domain_id,
               signal_handler_options=SignalHandlerOptions.NO)
    try:
        yield context
    finally:
        context.try_shutdown()


@contextlib.contextmanager
def executor_for(context, *nodes):
    executor = make_executor(context)
    for node in nodes:
        executor.add_node(node)
    try:
        yield executor
    finally:
        for node in nodes:
            node.destroy_node()


def spin_until(executor, predicate, timeout_s: float = 10.0, step_s: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        executor.spin_once(timeout_sec=step_s)
    return predicate()


def spin_for(executor, seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.01)


def processes_on_domain(domain_id: int, module: str) -> list[int]:
    """PIDs of ``python -m module`` processes running with ROS_DOMAIN_ID=domain_id."""
    found = []
    for entry in Path("/proc").iterdir():
        try:
            cmdline = (entry / "cmdline").read_bytes().split(b"\0")
            environ = (entry / "environ").read_bytes().split(b"\0")
        except (OSError, ValueError):
            continue
        if module.encode() in cmdline and f"ROS_DOMAIN_ID={domain_id}".encode() in environ:
            found.append(int(entry.name))
    return found


class StallsAfter:
    """A publisher that goes silent after its first ``last_k + 1`` messages: put in place of
    the reference node's (``node.pub``, which publishes k = 0, 1, 2, ... in order) before it
    publishes, the node stalls after sample ``last_k``'s reference, at a sample and not at a
    moment, however its look-ahead runs on a loaded machine."""

    def __init__(self, pub, last_k: int) -> None:
        self.pub, self.last_k, self.sent = pub, last_k, 0

    def publish(self, msg) -> None:
        if self.sent <= self.last_k:
            self.pub.publish(msg)
        self.sent += 1

    def get_subscription_count(self) -> int:
        return self.pub.get_subscription_count()


def stall_reference_after(reference, last_k: int) -> None:
    """``reference``'s publisher a :class:`StallsAfter` (once; call before it publishes)."""
    if not isinstance(reference.pub, StallsAfter):
        reference.pub = StallsAfter(reference.pub, last_k)


class FakePlant(Node):
    def __init__(self, context) -> None:
        super().__init__("fake_plant", context=context)
        self.pub_state = self.create_publisher(JointState, c.JOINT_STATES, c.STATE_QOS)
        self.pub_grf = self.create_publisher(WrenchStamped, c.GRF, c.STATE_QOS)
        self.pub_ref = self.create_publisher(JointTrajectory, c.REFERENCE, c.REFERENCE_QOS)
        self.commands: list[np.ndarray] = []
        self.raw_commands: list[list[float]] = []
        self.diagnostics: dict = {}
        self.create_subscription(Float64MultiArray, c.COMMANDS, self._on_command, c.COMMAND_QOS)
        self.create_subscription(DiagnosticArray, c.DIAGNOSTICS, self._on_diag, c.DIAGNOSTICS_QOS)
        self.gait = load_gait()

    def _on_command(self, msg) -> None:
        self.raw_commands.append(list(msg.data))
        self.commands.append(command_from_msg(msg))

    def _on_diag(self, msg) -> None:
        for status in msg.status:
            if status.name == c.CONTROLLER_NODE:
                self.diagnostics = {"message": status.message, **{kv.key: kv.value for kv in status.values}}

    def matched_with(self, controller) -> bool:
        """The controller hears this plant's states and references, and it the commands."""
        return (controller.pub_cmd.get_subscription_count() >= 1
                and self.pub_state.get_subscription_count() >= 1
                and self.pub_ref.get_subscription_count() >= 1)

    def references(self, first: int, last: int) -> None:
        for k in range(first, last + 1):
            self.pub_ref.publish(reference_msg(k, RATE, self.gait.sample(k / RATE)))

    def state(self, k: int, grf: bool = True, msg: JointState | None = None) -> None:
        x = self.gait.sample(k / RATE)[:6]
        if grf:
            self.pub_grf.publish(grf_msg(k, RATE, 10.0, 50.0))
        self.pub_state.publish(msg if msg is not None else joint_state_msg(k, RATE, x, np.zeros(3)))

    def bad_state(self, k: int, **changes) -> JointState:
        msg = joint_state_msg(k, RATE, self.gait.sample(k / RATE)[:6], np.zeros(3))
        for name, value in changes.items():
            setattr(msg, name, value)
        return msg


class FakeController(Node):
    def __init__(self, context) -> None:
        super().__init__("fake_controller", context=context)
        self.pub = self.create_publisher(Float64MultiArray, c.COMMANDS, c.COMMAND_QOS)
        self.states: list[JointState] = []
        self.create_subscription(JointState, c.JOINT_STATES, self.states.append, c.STATE_QOS)
        self.create_subscription(WrenchStamped, c.GRF, lambda m: None, c.STATE_QOS)


class Observer(Node):
    """Plays the recorder: every sample's state, GRF, command and controller state."""

    def __init__(self, context) -> None:
        super().__init__("observer", context=context)
        self.states, self.grf, self.cstates, self.commands, self.diagnostics = {}, {}, {}, [], {}
        self.create_subscription(JointState, c.JOINT_STATES, self._on_state, c.STATE_QOS)
        self.create_subscription(WrenchStamped, c.GRF, self._on_grf, c.STATE_QOS)
        self.create_subscription(Float64MultiArray, c.CONTROLLER_STATE, self._on_cstate,
                                 c.CONTROLLER_STATE_QOS)
        self.create_subscription(Float64MultiArray, c.COMMANDS, lambda m: self.commands.append(list(m.data)),
                                 c.COMMAND_QOS)
        self.create_subscription(DiagnosticArray, c.DIAGNOSTICS, self._on_diag, c.DIAGNOSTICS_QOS)

    def _on_state(self, msg) -> None:
        s = joint_state_from_msg(msg, RATE)
        self.states[s.k] = s

    def _on_grf(self, msg) -> None:
        g = grf_from_msg(msg, RATE)
        self.grf[g.k] = (g.fx, g.fz)

    def _on_cstate(self, msg) -> None:
        v = controller_state_from_msg(msg)
        self.cstates[int(round(v[0] * RATE))] = v

    def _on_diag(self, msg) -> None:
        for status in msg.status:
            self.diagnostics[status.name] = values_from_status(status)
