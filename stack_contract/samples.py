"""Validated samples of the contract's topics, joints matched by NAME.

Sample k of the loop is at t_k = k / rate; its stamp is ``round(k · 1e9 / rate)`` ns
and a receiver recovers k by rounding (INTERFACES.md). What a valid message is lives
here once, for every reader:

* its structure: joint names (each contract joint once, no other), lengths, the GRF
  frame, one trajectory point, a /controller/state layout label naming every quantity;
* its values: :data:`stack_contract.rules.VALUE_RULES` (finite, within bounds), applied
  to the values in the contract's joint order (hip_vertical, thigh, knee).

A message that breaks the contract raises :class:`MessageRejected` with a short machine
``reason`` (a counter key) and a human ``detail``; a reader never returns a non-finite
number. Each topic has:

* ``*_from_cdr(data)``: one serialized message (the nodes' raw subscriptions). The
  contract's own shape is read by template (:class:`stack_contract.cdr.FixedLayout`,
  ≈ 2–6 µs per message), anything else by the general reader and the same checks;
* ``*_sample(fields...)``: the same from decoded fields (rclpy messages go through
  these in ``stack_common.conversions``);
* ``*_from_cdr_many(buffer, offsets, lengths)``: a batch (a bag chunk's messages of one
  topic, for the analysis): the template read in a compiled loop and the value rule on
  the whole array; the messages of any other shape through ``*_from_cdr``;
* ``*_cdr(...)``: the bytes a node publishes.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from . import cdr
from .names import (
    COMMAND_LABEL,
    CONTROLLER_STATE_FIELDS,
    CONTROLLER_STATE_LABEL,
    CONTROLLER_STATE_SIZE,
    CONTROLLER_STATE_SLICES,
    GRF_FRAME,
    JOINT_INDEX,
    JOINT_NAMES,
    N_JOINTS,
    sample_from_ns,
    stamp_ns,
)
from .rules import (  # noqa: F401 (the reasons are part of this module's API)
    BAD_FRAME,
    BAD_LAYOUT,
    DUPLICATE_JOINT,
    MALFORMED,
    MISSING_JOINT,
    NON_FINITE,
    OUT_OF_RANGE,
    UNKNOWN_JOINT,
    VALUE_RULES,
    WRONG_LENGTH,
    MessageRejected,
    ValueRule,
)

_JOINT_STATE_RULE = VALUE_RULES["joint_state"]
_GRF_RULE = VALUE_RULES["grf"]
_REFERENCE_RULE = VALUE_RULES["reference"]
_COMMAND_RULE = VALUE_RULES["command"]
_CONTROLLER_STATE_RULE = VALUE_RULES["controller_state"]

_ZEROS3 = (0.0, 0.0, 0.0)
# The contract's own message shapes (names, frame, lengths fixed): read and written by
# template, the general CDR reader for anything else.
JOINT_STATE_LAYOUT = cdr.FixedLayout(cdr.joint_state_writer(0, JOINT_NAMES, _ZEROS3, _ZEROS3, _ZEROS3),
                                     stamped=True)
GRF_LAYOUT = cdr.FixedLayout(cdr.wrench_stamped_writer(0, GRF_FRAME, _ZEROS3, _ZEROS3), stamped=True)
REFERENCE_LAYOUT = cdr.FixedLayout(
    cdr.joint_trajectory_point_writer(0, JOINT_NAMES, _ZEROS3, _ZEROS3, _ZEROS3), stamped=True)
COMMAND_LAYOUT = cdr.FixedLayout(cdr.float64_multi_array_writer(COMMAND_LABEL, _ZEROS3), stamped=False)
CONTROLLER_STATE_LAYOUT = cdr.FixedLayout(
    cdr.float64_multi_array_writer(CONTROLLER_STATE_LABEL, (0.0,) * CONTROLLER_STATE_SIZE), stamped=False)


def _decoded(read, data: bytes, topic: str):
    """``read(data)`` from stack_contract.cdr, a malformed message as MessageRejected."""
    try:
        return read(data)
    except cdr.CdrError as exc:
        raise MessageRejected(MALFORMED, f"{topic}: {exc}") from None


def _checked(rule, values) -> None:
    rejected = rule.violation(values)
    if rejected is not None:
        raise rejected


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


def _reordered(values, order: list[int]) -> list[float]:
    return [values[i] for i in order]


# --- batches (the analysis' path) -----------------------------------------------------------

@dataclass
class Batch:
    """The valid messages of a batch, in input order, and the rejected ones.

    ``index[j]``: which input message row j came from; ``stamp_ns[j]``: its header
    stamp (0 for the unstamped commands and controller states); ``values[j]``: the sample's
    values in the contract's order (see each ``*_from_cdr_many``); ``present[j]``: False
    where an optional part was left empty (a /joint_states effort: NaN then).
    """

    index: np.ndarray  # (m,) int64
    stamp_ns: np.ndarray  # (m,) int64
    values: np.ndarray  # (m, width)
    present: np.ndarray  # (m,) bool
    rejected: list[tuple[int, MessageRejected]] = field(default_factory=list)


def _many(layout: cdr.FixedLayout, rule, fast_rows: Callable, one_row: Callable, width: int,
          buffer: np.ndarray, offsets: np.ndarray, lengths: np.ndarray) -> Batch:
    """A batch read as ``one_row(bytes)`` would read each message, the template's rows at once.

    ``fast_rows(stamps, values)`` -> (stamps, rows) maps the template's raw values to the
    sample's (after ``rule`` has passed them); ``one_row(data)`` -> (stamp_ns, row, present)
    or MessageRejected is the one-message path for every other message.
    """
    ok, stamps, raw = layout.read_many(buffer, offsets, lengths)
    bad_values = np.zeros(len(ok), dtype=bool)
    all_ok = bool(ok.all())
    if all_ok:
        bad_values = rule.violations(raw)
        if not bad_values.any():  # the contract's own messages, all valid: the common case
            stamps, values = fast_rows(stamps, raw)
            return Batch(np.arange(len(ok)), stamps, values, np.ones(len(ok), dtype=bool))
    elif ok.any():
        bad_values[ok] = rule.violations(raw[ok])
    rejected = [(int(i), rule.violation(raw[i].tolist())) for i in np.flatnonzero(bad_values)]
    fast = ok & ~bad_values
    out_stamps = np.zeros(len(ok), dtype=np.int64)
    out_values = np.full((len(ok), width), np.nan)
    present = np.ones(len(ok), dtype=bool)
    out_stamps[fast], out_values[fast] = fast_rows(stamps[fast], raw[fast])
    valid = fast.copy()
    for i in np.flatnonzero(~ok):
        start = int(offsets[i])
        try:
            stamp, row, given = one_row(bytes(buffer[start:start + int(lengths[i])]))
        except MessageRejected as exc:
            rejected.append((int(i), exc))
            continue
        out_stamps[i], present[i], valid[i] = stamp, given, True
        out_values[i, :len(row)] = row
    rejected.sort(key=lambda item: item[0])
    return Batch(np.flatnonzero(valid), out_stamps[valid], out_values[valid], present[valid], rejected)


def _identity(stamps, values):
    return stamps, values


# --- /joint_states ---------------------------------------------------------------------

@dataclass(frozen=True)
class JointSample:
    """One validated /joint_states sample in the contract's joint order."""

    k: int
    stamp_ns: int
    q: np.ndarray  # (3,) m, rad, rad
    dq: np.ndarray  # (3,) m/s, rad/s, rad/s
    effort: np.ndarray | None  # (3,) N, N·m, N·m (applied over the last period); None if left empty

    @property
    def state(self) -> np.ndarray:
        return np.concatenate([self.q, self.dq])


def joint_state_cdr(k: int, rate_hz: float, state, effort) -> bytes:
    """Sample k: state = [q(3), q̇(3)], effort = the effort applied over the last period."""
    state = np.asarray(state, dtype=np.float64)[:6].tolist()
    return JOINT_STATE_LAYOUT.write(stamp_ns(k, rate_hz),
                                    [*state, *np.asarray(effort, dtype=np.float64).tolist()])


def joint_state_values(names, position, velocity, effort) -> list[float]:
    """[q, q̇, effort] in the contract's joint order (effort omitted when left empty),
    validated; the structure and value rules of a /joint_states message."""
    if tuple(names) == JOINT_NAMES and len(position) == len(velocity) == N_JOINTS \
            and len(effort) in (0, N_JOINTS):
        values = [*position, *velocity, *effort]  # the contract's order already
    else:
        order = _joint_order(names, "/joint_states")
        n = len(names)
        for name, entries in (("position", position), ("velocity", velocity)):
            if len(entries) != n:
                raise MessageRejected(WRONG_LENGTH, f"/joint_states {name} has {len(entries)} entries "
                                      f"for {n} names")
        if len(effort) not in (0, n):
            raise MessageRejected(WRONG_LENGTH, f"/joint_states effort has {len(effort)} entries for "
                                  f"{n} names (must be {n} or empty)")
        values = [*_reordered(position, order), *_reordered(velocity, order),
                  *(_reordered(effort, order) if len(effort) else ())]
    _checked(_JOINT_STATE_RULE, values)
    return values


def joint_sample(ns: int, names, position, velocity, effort, rate_hz: float) -> JointSample:
    """A /joint_states sample from its fields, validated."""
    values = np.array(joint_state_values(names, position, velocity, effort), dtype=np.float64)
    return JointSample(sample_from_ns(ns, rate_hz), ns, values[0:3], values[3:6],
                       values[6:9] if values.size == 9 else None)


def joint_state_from_cdr(data: bytes, rate_hz: float) -> JointSample:
    fixed = JOINT_STATE_LAYOUT.read(data)
    if fixed is not None:  # the contract's own shape: the values in order, the value rule only
        ns, values = fixed
        _checked(_JOINT_STATE_RULE, values)
        values = np.array(values, dtype=np.float64)
        return JointSample(sample_from_ns(ns, rate_hz), ns, values[0:3], values[3:6], values[6:9])
    m = _decoded(cdr.read_joint_state, data, "/joint_states")
    return joint_sample(m.stamp_ns, m.name, m.position, m.velocity, m.effort, rate_hz)


def _joint_state_row(data: bytes):
    m = _decoded(cdr.read_joint_state, data, "/joint_states")
    values = joint_state_values(m.name, m.position, m.velocity, m.effort)
    return m.stamp_ns, values, len(values) == 9


def joint_states_from_cdr_many(buffer, offsets, lengths) -> Batch:
    """Rows [q(3), q̇(3), effort(3)] (effort NaN and ``present`` False where left empty)."""
    return _many(JOINT_STATE_LAYOUT, _JOINT_STATE_RULE, _identity, _joint_state_row, 9,
                 buffer, offsets, lengths)


# --- /grf ------------------------------------------------------------------------------

@dataclass(frozen=True)
class GrfSample:
    k: int
    stamp_ns: int
    fx: float  # N, the paper's Fx = β Fz ≥ 0 (Eq. 4): −force.x of the message
    fz: float  # N, the paper's Fz ≥ 0 (Eq. 3): force.z of the message


def grf_cdr(k: int, rate_hz: float, fx: float, fz: float) -> bytes:
    """The belt's force on the foot in the treadmill frame: force.x = −Fx, force.z = +Fz."""
    return GRF_LAYOUT.write(stamp_ns(k, rate_hz), (-float(fx), 0.0, float(fz), 0.0, 0.0, 0.0))


def grf_values(frame_id: str, force, torque) -> tuple[float, float]:
    """The paper's (Fx, Fz) from a validated /grf message's fields."""
    if frame_id != GRF_FRAME:
        raise MessageRejected(BAD_FRAME, f"/grf frame_id {frame_id!r}, expected {GRF_FRAME!r}")
    _checked(_GRF_RULE, (*force, *torque))
    return -force[0], force[2]


def grf_sample(ns: int, frame_id: str, force, torque, rate_hz: float) -> GrfSample:
    fx, fz = grf_values(frame_id, force, torque)
    return GrfSample(sample_from_ns(ns, rate_hz), ns, fx, fz)


def grf_from_cdr(data: bytes, rate_hz: float) -> GrfSample:
    fixed = GRF_LAYOUT.read(data)
    if fixed is not None:  # the contract's own shape: the frame is the template's
        ns, values = fixed
        _checked(_GRF_RULE, values)
        return GrfSample(sample_from_ns(ns, rate_hz), ns, -values[0], values[2])  # as grf_values
    m = _decoded(cdr.read_wrench_stamped, data, "/grf")
    return grf_sample(m.stamp_ns, m.frame_id, m.force, m.torque, rate_hz)


def _grf_row(data: bytes):
    m = _decoded(cdr.read_wrench_stamped, data, "/grf")
    return m.stamp_ns, grf_values(m.frame_id, m.force, m.torque), True


def _grf_fast_rows(stamps, values):
    return stamps, np.stack([-values[:, 0], values[:, 2]], axis=1)  # as grf_values


def grfs_from_cdr_many(buffer, offsets, lengths) -> Batch:
    """Rows [Fx, Fz] (the paper's, N)."""
    return _many(GRF_LAYOUT, _GRF_RULE, _grf_fast_rows, _grf_row, 2, buffer, offsets, lengths)


# --- /effort_controller/commands -----------------------------------------------------------

def command_cdr(effort) -> bytes:
    """[f_hip N, τ_thigh N·m, τ_knee N·m], labelled with the joint names."""
    return COMMAND_LAYOUT.write(None, np.asarray(effort, dtype=np.float64).tolist())


def command_values(label: str, data) -> list[float]:
    """The effort in contract order from a command's first layout label ("" when
    unlabelled or no dimension) and data, validated; a labelled layout is honoured."""
    if len(data) == N_JOINTS and label in (COMMAND_LABEL, ""):
        values = list(data)  # the contract's order
    elif label:
        names = label.split(",")
        order = _joint_order(names, "command layout")
        if len(data) != len(names):
            raise MessageRejected(WRONG_LENGTH, f"command has {len(data)} values for {len(names)} labels")
        values = _reordered(data, order)
    else:
        raise MessageRejected(WRONG_LENGTH, f"command has {len(data)} values, expected {N_JOINTS}")
    _checked(_COMMAND_RULE, values)
    return values


def command_effort(label: str, data) -> np.ndarray:
    return np.array(command_values(label, data), dtype=np.float64)


def command_from_cdr(data: bytes) -> np.ndarray:
    fixed = COMMAND_LAYOUT.read(data)
    if fixed is not None:  # the contract's own shape
        _checked(_COMMAND_RULE, fixed[1])
        return np.array(fixed[1], dtype=np.float64)
    m = _decoded(cdr.read_float64_multi_array, data, "command")
    return command_effort(m.dim[0].label if m.dim else "", m.data)


def _command_row(data: bytes):
    m = _decoded(cdr.read_float64_multi_array, data, "command")
    return 0, command_values(m.dim[0].label if m.dim else "", m.data), True


def commands_from_cdr_many(buffer, offsets, lengths) -> Batch:
    """Rows [f_hip, τ_thigh, τ_knee] (N, N·m, N·m)."""
    return _many(COMMAND_LAYOUT, _COMMAND_RULE, _identity, _command_row, 3, buffer, offsets, lengths)


# --- /reference ---------------------------------------------------------------------------

@dataclass(frozen=True)
class ReferenceSample:
    k: int
    reference: np.ndarray  # (9,) [qd, q̇d, q̈d]: m, rad; m/s, rad/s; m/s², rad/s²


def reference_cdr(k: int, rate_hz: float, reference) -> bytes:
    """One point: positions qd, velocities q̇d, accelerations q̈d (reference = (9,))."""
    return REFERENCE_LAYOUT.write(stamp_ns(k, rate_hz), np.asarray(reference, dtype=np.float64).tolist())


def reference_values(joint_names, points) -> list[float]:
    """[qd, q̇d, q̈d] in contract order, validated. ``points``: JointTrajectoryPoint
    messages or stack_contract.cdr fields (the same attribute names)."""
    if len(points) != 1:
        raise MessageRejected(WRONG_LENGTH, f"/reference has {len(points)} points, expected 1")
    point = points[0]
    if tuple(joint_names) == JOINT_NAMES and len(point.positions) == len(point.velocities) \
            == len(point.accelerations) == N_JOINTS:
        values = [*point.positions, *point.velocities, *point.accelerations]  # the contract's order
    else:
        order = _joint_order(joint_names, "/reference")
        n = len(joint_names)
        values = []
        for name in ("positions", "velocities", "accelerations"):
            entries = getattr(point, name)
            if len(entries) != n:
                raise MessageRejected(WRONG_LENGTH, f"/reference {name} has {len(entries)} entries "
                                      f"for {n} joints")
            values += _reordered(entries, order)
    _checked(_REFERENCE_RULE, values)
    return values


def reference_sample(ns: int, joint_names, points, rate_hz: float) -> ReferenceSample:
    return ReferenceSample(sample_from_ns(ns, rate_hz),
                           np.array(reference_values(joint_names, points), dtype=np.float64))


def reference_from_cdr(data: bytes, rate_hz: float) -> ReferenceSample:
    fixed = REFERENCE_LAYOUT.read(data)
    if fixed is not None:  # the contract's own shape
        ns, values = fixed
        _checked(_REFERENCE_RULE, values)
        return ReferenceSample(sample_from_ns(ns, rate_hz), np.array(values, dtype=np.float64))
    m = _decoded(cdr.read_joint_trajectory, data, "/reference")
    return reference_sample(m.stamp_ns, m.joint_names, m.points, rate_hz)


def _reference_row(data: bytes):
    m = _decoded(cdr.read_joint_trajectory, data, "/reference")
    return m.stamp_ns, reference_values(m.joint_names, m.points), True


def references_from_cdr_many(buffer, offsets, lengths) -> Batch:
    """Rows [qd(3), q̇d(3), q̈d(3)]."""
    return _many(REFERENCE_LAYOUT, _REFERENCE_RULE, _identity, _reference_row, 9, buffer, offsets, lengths)


# --- /controller/state -------------------------------------------------------------------

_STATE_GROUPS = tuple(CONTROLLER_STATE_SLICES)  # t_s, qr, dqr, s, s_delta, p_hat, u, te_hat


def state_layout(label: str) -> dict[str, slice]:
    """Where each /controller/state quantity sits, from ``layout.dim[0].label``: the
    contract's names (CONTROLLER_STATE_FIELDS) in any order, each group consecutive."""
    names = [n.strip() for n in label.split(",")]
    layout = {}
    for group in _STATE_GROUPS:
        wanted = CONTROLLER_STATE_FIELDS[CONTROLLER_STATE_SLICES[group]]
        if wanted[0] not in names:
            raise ValueError(f"label has no {wanted[0]!r} entry: {label!r}")
        start = names.index(wanted[0])
        if tuple(names[start:start + len(wanted)]) != wanted:
            raise ValueError(f"label needs {', '.join(wanted)} in a row: {label!r}")
        layout[group] = slice(start, start + len(wanted))
    return layout


_CONTRACT_LAYOUT = state_layout(CONTROLLER_STATE_LABEL)
assert all(_CONTRACT_LAYOUT[g] == CONTROLLER_STATE_SLICES[g] for g in _STATE_GROUPS)
_layouts: dict[str, dict[str, slice]] = {CONTROLLER_STATE_LABEL: _CONTRACT_LAYOUT}


def controller_state_values(label: str, data) -> list[float]:
    """The 27 values in the contract's order (CONTROLLER_STATE_FIELDS), validated."""
    if label == CONTROLLER_STATE_LABEL and len(data) == CONTROLLER_STATE_SIZE:
        values = list(data)
    else:
        layout = _layouts.get(label)
        if layout is None:
            try:
                layout = state_layout(label)
            except ValueError as exc:
                raise MessageRejected(BAD_LAYOUT, f"/controller/state layout: {exc}") from None
            if len(_layouts) < 64:  # a few labels a run uses, not one per odd message
                _layouts[label] = layout
        needed = max(s.stop for s in layout.values())
        if len(data) < needed:
            raise MessageRejected(WRONG_LENGTH, f"/controller/state has {len(data)} values, "
                                  f"its label lists {needed}")
        values = [v for group in _STATE_GROUPS for v in data[layout[group]]]
    _checked(_CONTROLLER_STATE_RULE, values)
    return values


def controller_state_values_from_cdr(data: bytes) -> list[float]:
    fixed = CONTROLLER_STATE_LAYOUT.read(data)
    if fixed is not None:
        return controller_state_values(CONTROLLER_STATE_LABEL, fixed[1])
    m = _decoded(cdr.read_float64_multi_array, data, "/controller/state")
    return controller_state_values(m.dim[0].label if m.dim else "", m.data)


def controller_state_list(t_s: float, monitor, effort, te_hat) -> list[float]:
    """t_k, the core's monitor vector (qr, q̇r, s, s∆, p̂), effort u and T̂e, as published."""
    values = [float(t_s), *np.asarray(monitor, dtype=np.float64).tolist(),
              *np.asarray(effort, dtype=np.float64).tolist(), *np.asarray(te_hat, dtype=np.float64).tolist()]
    if len(values) != CONTROLLER_STATE_SIZE:
        raise ValueError(f"controller state has {len(values)} values, expected {CONTROLLER_STATE_SIZE}")
    return values


def controller_state_cdr(t_s: float, monitor, effort, te_hat) -> bytes:
    return CONTROLLER_STATE_LAYOUT.write(None, controller_state_list(t_s, monitor, effort, te_hat))


def controller_state_time_from_cdr(data: bytes) -> float | None:
    """t_s (the sample time a /controller/state message is for), or None if the message
    is not a valid controller state: the plants' latency figure, nothing on the control path."""
    try:
        return controller_state_values_from_cdr(data)[0]
    except MessageRejected:
        return None


def _controller_state_row(data: bytes):
    values = controller_state_values_from_cdr(data)
    return 0, values, True


def controller_states_from_cdr_many(buffer, offsets, lengths) -> Batch:
    """Rows of the 27 values in CONTROLLER_STATE_FIELDS order (t_s first); stamp_ns 0."""
    return _many(CONTROLLER_STATE_LAYOUT, _CONTROLLER_STATE_RULE, _identity, _controller_state_row,
                 CONTROLLER_STATE_SIZE, buffer, offsets, lengths)


# --- /clock --------------------------------------------------------------------------------

CLOCK_LAYOUT = cdr.FixedLayout(cdr.CdrWriter().stamp_ns(0), stamped=True)
_NO_VALUES = ValueRule("/clock", ())


def clock_cdr(k: int, rate_hz: float) -> bytes:
    return cdr.write_clock(stamp_ns(k, rate_hz))


def clock_from_cdr(data: bytes) -> int:
    """The time in ns."""
    return _decoded(cdr.read_clock, data, "/clock")


def _clock_row(data: bytes):
    return clock_from_cdr(data), [], True


def clocks_from_cdr_many(buffer, offsets, lengths) -> Batch:
    """Stamps only (no values)."""
    return _many(CLOCK_LAYOUT, _NO_VALUES, _identity, _clock_row, 0, buffer, offsets, lengths)

