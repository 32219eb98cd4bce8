"""Message <-> array conversion for the contract's topics, joints matched by NAME.

Sample k of the loop is at t_k = k / rate; its stamp is ``round(k · 1e9 / rate)`` ns
and a receiver recovers k by rounding (INTERFACES.md). Every ``*_from_msg`` reader
validates what it reads and raises :class:`MessageRejected` with a short machine
``reason`` (used as a counter key in /diagnostics) and a human ``detail``; it never
returns a non-finite number.

Writers build messages; readers return numpy arrays in the contract's joint order
(hip_vertical, thigh, knee), whatever order the sender used. Each topic has two
entry points over one validation: ``*_from_msg`` for an rclpy message and
``*_from_cdr`` for the serialized bytes a raw subscription takes (the nodes' hot
path, :mod:`stack_common.cdr`); ``*_cdr`` writers give the bytes to publish.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import WrenchStamped
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from stack_contract import cdr
from .contract import (
    COMMAND_LABEL,
    CONTROLLER_STATE_LABEL,
    CONTROLLER_STATE_SIZE,
    GRF_FRAME,
    JOINT_INDEX,
    JOINT_NAMES,
    N_JOINTS,
)
from stack_contract.names import sample_from_ns, stamp_ns  # noqa: F401 (part of this module's API)

# Rejection reasons (the keys of the rejected-message counters).
NON_FINITE = "non_finite"
WRONG_LENGTH = "wrong_length"
UNKNOWN_JOINT = "unknown_joint"
MISSING_JOINT = "missing_joint"
DUPLICATE_JOINT = "duplicate_joint"
BAD_FRAME = "bad_frame"
BAD_LAYOUT = "bad_layout"
MALFORMED = "malformed"  # bytes that are not a message of the topic's type


class MessageRejected(ValueError):
    """A message that breaks the contract: ``reason`` (counter key) and ``detail``."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


# --- time ----------------------------------------------------------------------------

def stamp_for_sample(k: int, rate_hz: float) -> Time:
    ns = stamp_ns(k, rate_hz)
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def time_to_ns(stamp: Time) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def clock_msg(k: int, rate_hz: float) -> Clock:
    return Clock(clock=stamp_for_sample(k, rate_hz))


def clock_cdr(k: int, rate_hz: float) -> bytes:
    return cdr.write_clock(stamp_ns(k, rate_hz))


# --- helpers ---------------------------------------------------------------------------

_ZEROS3 = (0.0, 0.0, 0.0)
# The contract's own message shapes (names, frame, lengths fixed): read and written
# by template, the general CDR reader for anything else (stack_common.cdr.FixedLayout).
_JOINT_STATE_LAYOUT = cdr.FixedLayout(
    cdr.joint_state_writer(0, JOINT_NAMES, _ZEROS3, _ZEROS3, _ZEROS3), stamped=True)
_GRF_LAYOUT = cdr.FixedLayout(cdr.wrench_stamped_writer(0, GRF_FRAME, _ZEROS3, _ZEROS3), stamped=True)
_REFERENCE_LAYOUT = cdr.FixedLayout(
    cdr.joint_trajectory_point_writer(0, JOINT_NAMES, _ZEROS3, _ZEROS3, _ZEROS3), stamped=True)


def _decoded(read, data: bytes, topic: str):
    """``read(data)`` from stack_common.cdr, a malformed message as MessageRejected."""
    try:
        return read(data)
    except cdr.CdrError as exc:
        raise MessageRejected(MALFORMED, f"{topic}: {exc}") from None


def _all_finite(values) -> bool:
    """For a handful of floats: ~10x faster than numpy's isfinite().all() on a new array."""
    return all(map(math.isfinite, values))


def _finite_array(values, what: str) -> np.ndarray:
    arr = np.array(values, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise MessageRejected(NON_FINITE, f"{what} has a non-finite entry {arr.tolist()}")
    return arr


def _joint_order(names, what: str) -> list[int]:
    """Index into the sender's arrays for each contract joint, or MessageRejected."""
    names = list(names)
    if len(set(names)) != len(names):
        raise MessageRejected(DUPLICATE_JOINT, f"{what} names a joint twice: {names}")
    unknown = [n for n in names if n not in JOINT_INDEX]
    if unknown:
        raise MessageRejected(UNKNOWN_JOINT, f"{what} has unknown joint(s) {unknown}; "
                              f"expected {list(JOINT_NAMES)}")
    missing = [n for n in JOINT_NAMES if n not in names]
    if missing:
        raise MessageRejected(MISSING_JOINT, f"{what} lacks joint(s) {missing}")
    return [names.index(n) for n in JOINT_NAMES]


# --- /joint_states ---------------------------------------------------------------------

def joint_state_cdr(k: int, rate_hz: float, state, effort) -> bytes:
    """As :func:`joint_state_msg`, serialized."""
    state = np.asarray(state, dtype=np.float64)[:6].tolist()
    return _JOINT_STATE_LAYOUT.write(stamp_ns(k, rate_hz),
                                     [*state, *np.asarray(effort, dtype=np.float64).tolist()])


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


@dataclass(frozen=True)
class JointSample:
    """One validated /joint_states sample in the contract's joint order."""

    k: int
    stamp_ns: int
    q: np.ndarray  # (3,) m, rad, rad
    dq: np.ndarray  # (3,)
    effort: np.ndarray | None  # (3,) or None when the sender left effort empty

    @property
    def state(self) -> np.ndarray:
        return np.concatenate([self.q, self.dq])


def joint_state_from_msg(msg: JointState, rate_hz: float) -> JointSample:
    return joint_sample(time_to_ns(msg.header.stamp), msg.name, msg.position, msg.velocity,
                        msg.effort, rate_hz)


def joint_state_from_cdr(data: bytes, rate_hz: float) -> JointSample:
    fixed = _JOINT_STATE_LAYOUT.read(data)
    if fixed is not None:  # the contract's own shape
        ns, values = fixed
        return joint_sample(ns, JOINT_NAMES, values[0:3], values[3:6], values[6:9], rate_hz)
    m = _decoded(cdr.read_joint_state, data, "/joint_states")
    return joint_sample(m.stamp_ns, m.name, m.position, m.velocity, m.effort, rate_hz)


def joint_sample(ns: int, names, position, velocity, effort, rate_hz: float) -> JointSample:
    """A /joint_states sample from its fields, validated (the contract's section on what a
    receiver rejects)."""
    if tuple(names) == JOINT_NAMES and len(position) == len(velocity) == N_JOINTS \
            and len(effort) in (0, N_JOINTS):
        # Fast path (the contract's own order): one finiteness check, one array.
        values = (*position, *velocity, *effort)
        if _all_finite(values):
            values = np.array(values, dtype=np.float64)
            return JointSample(sample_from_ns(ns, rate_hz), ns, values[0:3], values[3:6],
                               values[6:9] if values.size == 9 else None)
    order = _joint_order(names, "/joint_states")
    n = len(names)
    for field, values in (("position", position), ("velocity", velocity)):
        if len(values) != n:
            raise MessageRejected(WRONG_LENGTH, f"/joint_states {field} has "
                                  f"{len(values)} entries for {n} names")
    if len(effort) not in (0, n):
        raise MessageRejected(WRONG_LENGTH, f"/joint_states effort has {len(effort)} "
                              f"entries for {n} names (must be {n} or empty)")
    q = _finite_array(position, "/joint_states position")[order]
    dq = _finite_array(velocity, "/joint_states velocity")[order]
    effort = _finite_array(effort, "/joint_states effort")[order] if len(effort) else None
    return JointSample(sample_from_ns(ns, rate_hz), ns, q, dq, effort)


# --- /grf ------------------------------------------------------------------------------

def grf_cdr(k: int, rate_hz: float, fx: float, fz: float) -> bytes:
    """As :func:`grf_msg`, serialized."""
    return _GRF_LAYOUT.write(stamp_ns(k, rate_hz), (-float(fx), 0.0, float(fz), 0.0, 0.0, 0.0))


def grf_msg(k: int, rate_hz: float, fx: float, fz: float) -> WrenchStamped:
    """The belt's force on the foot in the treadmill frame: force.x = −Fx, force.z = +Fz."""
    msg = WrenchStamped()
    msg.header.stamp = stamp_for_sample(k, rate_hz)
    msg.header.frame_id = GRF_FRAME
    msg.wrench.force.x = -float(fx)
    msg.wrench.force.z = float(fz)
    return msg


@dataclass(frozen=True)
class GrfSample:
    k: int
    stamp_ns: int
    fx: float  # N, the paper's Fx = β Fz ≥ 0 (Eq. 4)
    fz: float  # N, the paper's Fz ≥ 0 (Eq. 3)


def grf_from_msg(msg: WrenchStamped, rate_hz: float) -> GrfSample:
    f, t = msg.wrench.force, msg.wrench.torque
    return grf_sample(time_to_ns(msg.header.stamp), msg.header.frame_id, (f.x, f.y, f.z),
                      (t.x, t.y, t.z), rate_hz)


def grf_from_cdr(data: bytes, rate_hz: float) -> GrfSample:
    fixed = _GRF_LAYOUT.read(data)
    if fixed is not None:  # the contract's own shape
        ns, values = fixed
        return grf_sample(ns, GRF_FRAME, values[0:3], values[3:6], rate_hz)
    m = _decoded(cdr.read_wrench_stamped, data, "/grf")
    return grf_sample(m.stamp_ns, m.frame_id, m.force, m.torque, rate_hz)


def grf_sample(ns: int, frame_id: str, force, torque, rate_hz: float) -> GrfSample:
    if frame_id != GRF_FRAME:
        raise MessageRejected(BAD_FRAME, f"/grf frame_id {frame_id!r}, expected {GRF_FRAME!r}")
    values = (*force, *torque)
    if not _all_finite(values):
        raise MessageRejected(NON_FINITE, f"/grf has a non-finite component {list(values)}")
    return GrfSample(sample_from_ns(ns, rate_hz), ns, -force[0], force[2])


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


_COMMAND_LAYOUT = cdr.FixedLayout(cdr.float64_multi_array_writer(COMMAND_LABEL, _ZEROS3), stamped=False)
_CONTROLLER_STATE_LAYOUT = cdr.FixedLayout(
    cdr.float64_multi_array_writer(CONTROLLER_STATE_LABEL, (0.0,) * CONTROLLER_STATE_SIZE), stamped=False)


def command_cdr(effort) -> bytes:
    """As :func:`command_msg`, serialized."""
    return _COMMAND_LAYOUT.write(None, np.asarray(effort, dtype=np.float64).tolist())


def command_from_msg(msg: Float64MultiArray) -> np.ndarray:
    """The effort in contract order; a labelled layout is honoured (joints by name)."""
    return command_effort(msg.layout.dim[0].label if msg.layout.dim else "", msg.data)


def command_from_cdr(data: bytes) -> np.ndarray:
    fixed = _COMMAND_LAYOUT.read(data)
    if fixed is not None:  # the contract's own shape
        return command_effort(COMMAND_LABEL, fixed[1])
    m = _decoded(cdr.read_float64_multi_array, data, "command")
    return command_effort(m.dim[0].label if m.dim else "", m.data)


def command_effort(label: str, data) -> np.ndarray:
    """``label``: the first layout dimension's ("" when unlabelled or no dimension)."""
    if len(data) == N_JOINTS and label in (COMMAND_LABEL, "") and _all_finite(data):
        return np.array(data, dtype=np.float64)  # fast path: the contract's order
    if label:
        names = label.split(",")
        order = _joint_order(names, "command layout")
        if len(data) != len(names):
            raise MessageRejected(WRONG_LENGTH, f"command has {len(data)} values for {len(names)} labels")
        return _finite_array(data, "command")[order]
    if len(data) != N_JOINTS:
        raise MessageRejected(WRONG_LENGTH, f"command has {len(data)} values, expected {N_JOINTS}")
    return _finite_array(data, "command")


# --- /reference ---------------------------------------------------------------------------

def reference_cdr(k: int, rate_hz: float, reference) -> bytes:
    """As :func:`reference_msg`, serialized."""
    return _REFERENCE_LAYOUT.write(stamp_ns(k, rate_hz), np.asarray(reference, dtype=np.float64).tolist())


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


@dataclass(frozen=True)
class ReferenceSample:
    k: int
    reference: np.ndarray  # (9,) [qd, q̇d, q̈d]


def reference_from_msg(msg: JointTrajectory, rate_hz: float) -> ReferenceSample:
    return reference_sample(time_to_ns(msg.header.stamp), msg.joint_names, msg.points, rate_hz)


def reference_from_cdr(data: bytes, rate_hz: float) -> ReferenceSample:
    fixed = _REFERENCE_LAYOUT.read(data)
    if fixed is not None:  # the contract's own shape
        ns, values = fixed
        if _all_finite(values):
            return ReferenceSample(sample_from_ns(ns, rate_hz), np.array(values, dtype=np.float64))
    m = _decoded(cdr.read_joint_trajectory, data, "/reference")
    return reference_sample(m.stamp_ns, m.joint_names, m.points, rate_hz)


def reference_sample(ns: int, joint_names, points, rate_hz: float) -> ReferenceSample:
    """``points``: JointTrajectoryPoint messages or stack_common.cdr fields (same names)."""
    if len(points) != 1:
        raise MessageRejected(WRONG_LENGTH, f"/reference has {len(points)} points, expected 1")
    point = points[0]
    k = sample_from_ns(ns, rate_hz)
    if tuple(joint_names) == JOINT_NAMES and len(point.positions) == len(point.velocities) \
            == len(point.accelerations) == N_JOINTS:
        values = (*point.positions, *point.velocities, *point.accelerations)
        if _all_finite(values):  # fast path: the contract's order
            return ReferenceSample(k, np.array(values, dtype=np.float64))
    order = _joint_order(joint_names, "/reference")
    n = len(joint_names)
    parts = []
    for field in ("positions", "velocities", "accelerations"):
        values = getattr(point, field)
        if len(values) != n:
            raise MessageRejected(WRONG_LENGTH,
                                  f"/reference {field} has {len(values)} entries for {n} joints")
        parts.append(_finite_array(values, f"/reference {field}")[order])
    return ReferenceSample(k, np.concatenate(parts))


# --- /controller/state -------------------------------------------------------------------

def _controller_state_values(t_s: float, monitor, effort, te_hat) -> list[float]:
    values = [float(t_s), *np.asarray(monitor, dtype=np.float64).tolist(),
              *np.asarray(effort, dtype=np.float64).tolist(), *np.asarray(te_hat, dtype=np.float64).tolist()]
    if len(values) != CONTROLLER_STATE_SIZE:
        raise ValueError(f"controller state has {len(values)} values, expected {CONTROLLER_STATE_SIZE}")
    return values


def controller_state_msg(t_s: float, monitor, effort, te_hat) -> Float64MultiArray:
    """t_k, the core's monitor vector (qr, q̇r, s, s∆, p̂), effort u and T̂e."""
    msg = Float64MultiArray()
    _layout(msg, CONTROLLER_STATE_LABEL, CONTROLLER_STATE_SIZE)
    msg.data = _controller_state_values(t_s, monitor, effort, te_hat)
    return msg


def controller_state_cdr(t_s: float, monitor, effort, te_hat) -> bytes:
    """As :func:`controller_state_msg`, serialized."""
    return _CONTROLLER_STATE_LAYOUT.write(None, _controller_state_values(t_s, monitor, effort, te_hat))


def controller_state_time_from_cdr(data: bytes) -> float | None:
    """t_s (the sample time a /controller/state message is for), or None if unreadable:
    the plants' latency figure, nothing on the control path."""
    fixed = _CONTROLLER_STATE_LAYOUT.read(data)
    if fixed is not None:
        values = fixed[1]
    else:
        try:
            values = cdr.read_float64_multi_array(data).data
        except cdr.CdrError:
            return None
    return values[0] if values and math.isfinite(values[0]) else None


def controller_state_from_msg(msg: Float64MultiArray) -> np.ndarray:
    if not msg.layout.dim or msg.layout.dim[0].label != CONTROLLER_STATE_LABEL:
        raise MessageRejected(BAD_LAYOUT, "/controller/state layout label does not match the contract")
    if len(msg.data) != CONTROLLER_STATE_SIZE:
        raise MessageRejected(WRONG_LENGTH, f"/controller/state has {len(msg.data)} values")
    return np.array(msg.data, dtype=np.float64)
