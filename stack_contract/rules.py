"""What a valid value is: the one table of value rules, and the reasons a message is rejected.

Every reader of the contract's topics (the nodes one message at a time, the offline
analysis a batch at a time, :mod:`stack_contract.samples`) applies these rules to the
values of a sample in the contract's joint order, after its structure (names, lengths,
frame, layout) has been checked. A value is valid when it is finite and within its
field's bounds; :data:`VALUE_RULES` holds the bounds, one row per field with its
units and the physical reason for its bounds. Bounds not stated are the whole finite
range (finite is the only rule then). The bounds are what a leg on this rig can
physically do, well beyond the paper's trial (its peaks: |q̇| 0.24 m/s, 2.6 and
6.4 rad/s; |u| 3752 N, 201 and 145 N·m; Fz 825 N): a value beyond is a corrupted or
forged message (the probe's q̇ = 1e200), not a measurement, and is rejected
(``out_of_range``) before it reaches any computation.

A stamp is judged too (:mod:`stack_contract.freshness`): one from the future beyond
:data:`FUTURE_BOUND_S` is rejected (``future_stamp``).

Each rule is evaluated two ways from the same numbers: :meth:`ValueRule.violation` for
one message (a few Python comparisons: the nodes' hot path takes ~1 µs for it) and
:meth:`ValueRule.violations` for an (n, k) array (numpy, the analysis); tests hold the
two to the same answer on the same values.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass

import numpy as np

from prosthesis_core.closed_loop import ClosedLoopSettings

from .names import CONTROLLER_STATE_FIELDS, CONTROLLER_STATE_SIZE, CONTROLLER_STATE_SLICES, JOINT_NAMES

# Rejection reasons (the keys of the rejected-message counters in /diagnostics and in
# the analysis' report).
NON_FINITE = "non_finite"
OUT_OF_RANGE = "out_of_range"
WRONG_LENGTH = "wrong_length"
UNKNOWN_JOINT = "unknown_joint"
MISSING_JOINT = "missing_joint"
DUPLICATE_JOINT = "duplicate_joint"
BAD_FRAME = "bad_frame"
BAD_LAYOUT = "bad_layout"
MALFORMED = "malformed"  # bytes that are not a message of the topic's type
FUTURE_STAMP = "future_stamp"  # a stamp beyond the reader's bound ahead of its plant's clock

# How far ahead of the plant's newest state (plus the wall time since it arrived) a state or
# GRF stamp may lie. A plant's samples advance one period at a time (a lost UDP packet or a
# skipped rig period is a gap of a few); a pause of the plant is covered by the wall-time
# allowance. It equals the controller's default max_state_age_s: a GRF inside the bound
# cannot make the next state stale.
FUTURE_BOUND_S = 0.05
# /reference is published ahead of the plant (the reference node's look-ahead, at most
# REFERENCE_QOS.depth - 1 = 999 samples): a reference more than this many samples ahead of
# the plant's newest state is from the future (the controller keeps this many).
REFERENCE_WINDOW_SAMPLES = 2000

FINITE_MAX = sys.float_info.max  # |v| ≤ this is "finite": the default bound


class MessageRejected(ValueError):
    """A message that breaks the contract: ``reason`` (counter key) and ``detail``."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True)
class Field:
    """One field of a sample: its entries' names and units, the bounds of each entry and
    the physical reason for them (``why``, required when a bound is stated)."""

    name: str  # as in the message ("velocity", "force", ...)
    entries: tuple[str, ...]  # one name per value (joints, axes)
    units: tuple[str, ...]
    low: float | tuple[float, ...] = -FINITE_MAX  # one bound for all entries, or one each
    high: float | tuple[float, ...] = FINITE_MAX
    why: str = ""

    def __post_init__(self) -> None:
        if len(self.units) != len(self.entries):
            raise ValueError(f"{self.name}: {len(self.entries)} entries, {len(self.units)} units")
        for bound in (self.low, self.high):
            if isinstance(bound, tuple) and len(bound) != len(self.entries):
                raise ValueError(f"{self.name}: {len(bound)} bounds for {len(self.entries)} entries")
        pairs = zip(self.lows, self.highs, strict=True)
        if not all(-FINITE_MAX <= lo <= hi <= FINITE_MAX for lo, hi in pairs):
            raise ValueError(f"{self.name}: bounds {self.lows} .. {self.highs} must be finite and ordered")
        if self.bounded and not self.why:
            raise ValueError(f"{self.name}: a bounded field says why (its physical reason)")

    @property
    def bounded(self) -> bool:
        return any(lo != -FINITE_MAX for lo in self.lows) or any(hi != FINITE_MAX for hi in self.highs)

    @property
    def lows(self) -> tuple[float, ...]:
        return self.low if isinstance(self.low, tuple) else (self.low,) * len(self.entries)

    @property
    def highs(self) -> tuple[float, ...]:
        return self.high if isinstance(self.high, tuple) else (self.high,) * len(self.entries)


class ValueRule:
    """The values of one sample kind in order (fields concatenated), each finite and in bounds."""

    def __init__(self, topic: str, fields: tuple[Field, ...]) -> None:
        self.topic = topic
        self.fields = fields
        self.size = sum(len(f.entries) for f in fields)
        self._lows = tuple(v for f in fields for v in f.lows)
        self._highs = tuple(v for f in fields for v in f.highs)
        self._low_array = np.array(self._lows)
        self._high_array = np.array(self._highs)
        # Within ±FINITE_MAX is the same as finite; math.isfinite says it faster.
        self._finite_only = all(v == -FINITE_MAX for v in self._lows) and all(v == FINITE_MAX
                                                                               for v in self._highs)

    def violation(self, values) -> MessageRejected | None:
        """None if every value is valid, else why not. ``values`` may stop early (a
        /joint_states without effort): the missing entries are not checked."""
        if self._finite_only:
            if all(map(math.isfinite, values)):
                return None
        else:
            for v, low, high in zip(values, self._lows, self._highs):  # noqa: B905 (may be shorter)
                if not low <= v <= high:  # False for NaN, and for ±inf within finite bounds
                    break
            else:
                return None
        return self._explain(list(values))

    def violations(self, values: np.ndarray) -> np.ndarray:
        """(n,) True where row i of the (n, size) array breaks the rule."""
        return ~np.all((values >= self._low_array) & (values <= self._high_array), axis=1)

    def _explain(self, values: list) -> MessageRejected:
        start = 0
        for f in self.fields:
            part = values[start:start + len(f.entries)]
            for entry, unit, low, high, v in zip(f.entries, f.units, f.lows, f.highs, part):  # noqa: B905
                if not math.isfinite(v):
                    return MessageRejected(NON_FINITE, f"{self.topic} {f.name} has a non-finite entry {part}")
                if not low <= v <= high:
                    return MessageRejected(OUT_OF_RANGE, f"{self.topic} {f.name} {entry} = {v:g} {unit} "
                                           f"outside [{low:g}, {high:g}] {unit}")
            start += len(f.entries)
        raise AssertionError("_explain called on valid values")


_JOINTS = JOINT_NAMES
_POSITION_UNITS = ("m", "rad", "rad")
_VELOCITY_UNITS = ("m/s", "rad/s", "rad/s")
_EFFORT_UNITS = ("N", "N·m", "N·m")
_AXES = ("x", "y", "z")


def _controller_state_units() -> tuple[str, ...]:
    per_group = {"t_s": ("s",), "qr": _POSITION_UNITS, "dqr": _VELOCITY_UNITS, "s": _VELOCITY_UNITS,
                 "s_delta": _VELOCITY_UNITS, "u": _EFFORT_UNITS, "te_hat": _EFFORT_UNITS,
                 # p̂ of Eq. 14: kg, kg·m, kg·m, kg·m², kg·m², kg·m², N·m·s, N
                 "p_hat": ("kg", "kg·m", "kg·m", "kg·m²", "kg·m²", "kg·m²", "N·m·s", "N")}
    units = [""] * CONTROLLER_STATE_SIZE
    for group, where in CONTROLLER_STATE_SLICES.items():
        units[where] = per_group[group]
    return tuple(units)


def _symmetric(name: str, entries, units, high: tuple[float, ...], why: str) -> Field:
    """A field whose entries lie in [-high, high]."""
    return Field(name, entries, units, low=tuple(-h for h in high), high=high, why=why)


# The bounds, each with its physical reason (the trial's figures: the paper's gains, nominal
# plant, `tuner evaluate`). ClosedLoopSettings holds the two the offline loop judges
# divergence by; the table takes them from there.
_DIVERGED = ClosedLoopSettings()
EFFORT_BOUND = _DIVERGED.effort_bound  # N, N·m, N·m
POSITION_BOUND = (2 * _DIVERGED.hip_travel_bound_m, 2 * math.pi, 2 * math.pi)  # m, rad, rad
VELOCITY_BOUND = (20.0, 100.0, 100.0)  # m/s, rad/s, rad/s
ACCELERATION_BOUND = (1000.0, 1.0e4, 1.0e4)  # m/s², rad/s², rad/s²
FORCE_BOUND = 1.0e5  # N, each axis of the GRF
TORQUE_BOUND = 1.0e5  # N·m, each axis of the GRF's torque (the contract sends 0)

_WHY_POSITION = ("the hip within twice the carriage travel at which the offline loop calls a trial "
                 "diverged (±0.5 m); thigh and knee within one turn (their end stops lie well "
                 "inside it; a value beyond is degrees, or a leg that ran away)")
_WHY_VELOCITY = ("the carriage (51 kg) pushed by the whole effort bound over the whole position bound "
                 "reaches 19.8 m/s; 100 rad/s is fifteen times the trial's fastest knee (6.4 rad/s) "
                 "and four times the fastest human knee (~25 rad/s in a kick)")
_WHY_EFFORT = ("the offline loop's divergence bound (ClosedLoopSettings.effort_bound), 2.7 times the "
               "trial's hip peak and seventy times its knee peak; a controller clamps to its "
               "effort_limit inside it")
_WHY_ACCELERATION = ("a hundred g at the hip, 10⁴ rad/s² at the joints: ~100 times the bundled gait's "
                     "peaks (3.4 m/s², 27 and 113 rad/s²)")
_WHY_GRF = ("two hundred times the leg's weight (51 kg, 500 N); the trial's peak Fz is 825 N, the "
            "belt (37 kN/m) pressed by the hip's whole position bound gives 37 kN")
_POSITION = _symmetric("position", _JOINTS, _POSITION_UNITS, POSITION_BOUND, _WHY_POSITION)
_VELOCITY = _symmetric("velocity", _JOINTS, _VELOCITY_UNITS, VELOCITY_BOUND, _WHY_VELOCITY)
_EFFORT_HIGH = tuple(EFFORT_BOUND)


def _controller_state_bounds(sign: int) -> tuple[float, ...]:
    bounds = [sign * FINITE_MAX] * CONTROLLER_STATE_SIZE
    bounds[CONTROLLER_STATE_SLICES["u"]] = [sign * b for b in EFFORT_BOUND]
    return tuple(bounds)


# The one table: every field of every sample kind, its units and bounds.
VALUE_RULES = {
    "joint_state": ValueRule("/joint_states", (
        _POSITION,
        _VELOCITY,
        _symmetric("effort", _JOINTS, _EFFORT_UNITS, _EFFORT_HIGH, _WHY_EFFORT),
    )),
    "grf": ValueRule("/grf", (
        _symmetric("force", _AXES, ("N",) * 3, (FORCE_BOUND,) * 3, _WHY_GRF),
        _symmetric("torque", _AXES, ("N·m",) * 3, (TORQUE_BOUND,) * 3, _WHY_GRF + " (times 1 m)"),
    )),
    "reference": ValueRule("/reference", (
        _symmetric("positions", _JOINTS, _POSITION_UNITS, POSITION_BOUND, _WHY_POSITION),
        _symmetric("velocities", _JOINTS, _VELOCITY_UNITS, VELOCITY_BOUND, _WHY_VELOCITY),
        _symmetric("accelerations", _JOINTS, ("m/s²", "rad/s²", "rad/s²"), ACCELERATION_BOUND,
                   _WHY_ACCELERATION),
    )),
    "command": ValueRule("command", (
        _symmetric("effort", _JOINTS, _EFFORT_UNITS, _EFFORT_HIGH, _WHY_EFFORT),
    )),
    "controller_state": ValueRule("/controller/state", (
        Field("data", CONTROLLER_STATE_FIELDS, _controller_state_units(),
              low=_controller_state_bounds(-1), high=_controller_state_bounds(1),
              why="u (the effort published) within the effort bound; the rest finite"),
    )),
}
