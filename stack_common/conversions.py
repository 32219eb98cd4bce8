"""rclpy message <-> array conversion for the contract's topics: the nodes' adapter.

What a valid message is, and the serialized (CDR) readers and writers the nodes' raw
subscriptions and publishers use, live in the rclpy-free :mod:`stack_contract.samples`
and are re-exported here. This module adds the rclpy side: ``*_msg`` builds a message,
``*_from_msg`` reads one through the same validation (raising
:class:`MessageRejected` with a ``reason`` and a ``detail``).
"""

from __future__ import annotations

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import WrenchStamped
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from stack_contract.names import (
    COMMAND_LABEL,
    CONTROLLER_STATE_LABEL,
    CONTROLLER_STATE_SIZE,
    GRF_FRAME,
    JOINT_NAMES,
    N_JOINTS,
)
from stack_contract.samples import (  # noqa: F401 (re-exported: the nodes' one import)
    BAD_FRAME,
    BAD_LAYOUT,
    DUPLICATE_JOINT,
    MALFORMED,
    MISSING_JOINT,
    NON_FINITE,
    OUT_OF_RANGE,
    UNKNOWN_JOINT,
    WRONG_LENGTH,
    GrfSample,
    JointSample,
    MessageRejected,
    ReferenceSample,
    clock_cdr,
    command_cdr,
    command_effort,
    command_from_cdr,
    controller_state_cdr,
    controller_state_list,
    controller_state_time_from_cdr,
    controller_state_values,
    grf_cdr,
    grf_from_cdr,
    grf_sample,
    joint_sample,
    joint_state_cdr,
    joint_state_from_cdr,
    reference_cdr,
    reference_from_cdr,
    reference_sample,
    sample_from_ns,
    stamp_ns,
)

# --- time ----------------------------------------------------------------------------

def stamp_for_sample(k: int, rate_hz: float) -> Time:
    ns = stamp_ns(k, rate_hz)
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def time_to_ns(stamp: Time) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def clock_msg(k: int, rate_hz: float) -> Clock:
    return Clock(clock=stamp_for_sample(k, rate_hz))


# --- /joint_states ---------------------------------------------------------------------

def joint_state_msg(k: int, rate_hz: float, state, effort) -> JointState:
    """Sample k: state = [q(3), q̇(3)], effort = the effort applied over the last period."""
    msg = JointState()
    msg.header.stamp = stamp_for_sample(k, rate_hz)
    msg.name = list(JOINT_NAMES)
    state = np.asarray(state, dtype=np.float64)
    msg.position = state[:3].tolist()
    msg.velocity = state[3:6].tolist()
    msg.effort = np.asarray(effort, dtype=np.float64).tolist()
    return msg


def joint_state_from_msg(msg: JointState, rate_hz: float) -> JointSample:
    return joint_sample(time_to_ns(msg.header.stamp), msg.name, msg.position, msg.velocity,
                        msg.effort, rate_hz)


# --- /grf ------------------------------------------------------------------------------

def grf_msg(k: int, rate_hz: float, fx: float, fz: float) -> WrenchStamped:
    """The belt's force on the foot in the treadmill frame: force.x = −Fx, force.z = +Fz."""
    msg = WrenchStamped()
    msg.header.stamp = stamp_for_sample(k, rate_hz)
    msg.header.frame_id = GRF_FRAME
    msg.wrench.force.x = -float(fx)
    msg.wrench.force.z = float(fz)
    return msg


def grf_from_msg(msg: WrenchStamped, rate_hz: float) -> GrfSample:
    f, t = msg.wrench.force, msg.wrench.torque
    return grf_sample(time_to_ns(msg.header.stamp), msg.header.frame_id, (f.x, f.y, f.z),
                      (t.x, t.y, t.z), rate_hz)


# --- /effort_controller/commands -----------------------------------------------------------

def _layout(msg: Float64MultiArray, label: str, size: int) -> None:
    msg.layout.dim = [MultiArrayDimension(label=label, size=size, stride=size)]
    msg.layout.data_offset = 0


def command_msg(effort) -> Float64MultiArray:
    """[f_hip N, τ_thigh N·m, τ_knee N·m], labelled with the joint names."""
    msg = Float64MultiArray()
    _layout(msg, COMMAND_LABEL, N_JOINTS)
    msg.data = np.asarray(effort, dtype=np.float64).tolist()
    return msg


def command_from_msg(msg: Float64MultiArray) -> np.ndarray:
    """The effort in contract order; a labelled layout is honoured (joints by name)."""
    return command_effort(msg.layout.dim[0].label if msg.layout.dim else "", msg.data)


# --- /reference ---------------------------------------------------------------------------

def reference_msg(k: int, rate_hz: float, reference) -> JointTrajectory:
    """One point: positions qd, velocities q̇d, accelerations q̈d (reference = (9,))."""
    ref = np.asarray(reference, dtype=np.float64)
    msg = JointTrajectory()
    msg.header.stamp = stamp_for_sample(k, rate_hz)
    msg.joint_names = list(JOINT_NAMES)
    point = JointTrajectoryPoint()
    point.positions = ref[0:3].tolist()
    point.velocities = ref[3:6].tolist()
    point.accelerations = ref[6:9].tolist()
    msg.points = [point]
    return msg


def reference_from_msg(msg: JointTrajectory, rate_hz: float) -> ReferenceSample:
    return reference_sample(time_to_ns(msg.header.stamp), msg.joint_names, msg.points, rate_hz)


# --- /controller/state -------------------------------------------------------------------

def controller_state_msg(t_s: float, monitor, effort, te_hat) -> Float64MultiArray:
    """t_k, the core's monitor vector (qr, q̇r, s, s∆, p̂), effort u and T̂e."""
    msg = Float64MultiArray()
    _layout(msg, CONTROLLER_STATE_LABEL, CONTROLLER_STATE_SIZE)
    msg.data = controller_state_list(t_s, monitor, effort, te_hat)
    return msg


def controller_state_from_msg(msg: Float64MultiArray) -> np.ndarray:
    """The 27 values in the contract's order (CONTROLLER_STATE_FIELDS), validated."""
    label = msg.layout.dim[0].label if msg.layout.dim else ""
    return np.array(controller_state_values(label, msg.data), dtype=np.float64)
