"""What a valid value is: the one table of value rules, and the reasons a message is rejected.

Every reader of the contract's topics (the nodes one message at a time, the offline
analysis a batch at a time, :mod:`stack_contract.samples`) applies these rules to the
values of a sample in the contract's joint order, after its structure (names, lengths,
frame, layout) has been checked. A value is valid when it is finite and within its
field's bounds; :data:`VALUE_RULES` holds the bounds, one row per field with its
units. Bounds not stated are the whole finite range (finite is the only rule then).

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

FINITE_MAX = sys.float_info.max  # |v| ≤ this is "finite": the default bound


class MessageRejected(ValueError):
    """A message that breaks the contract: ``reason`` (counter key) and ``detail``."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True)
class Field:
    """One field of a sample: its entries' names and units, and the bounds of each entry."""

    name: str  # as in the message ("velocity", "force", ...)
    entries: tuple[str, ...]  # one name per value (joints, axes)
    units: tuple[str, ...]
    low: float | tuple[float, ...] = -FINITE_MAX  # one bound for all entries, or one each
    high: float | tuple[float, ...] = FINITE_MAX

    def __post_init__(self) -> None:
        if len(self.units) != len(self.entries):
            raise ValueError(f"{self.name}: {len(self.entries)} entries, {len(self.units)} units")
        for bound in (self.low, self.high):
            if isinstance(bound, tuple) and len(bound) != len(self.entries):
                raise ValueError(f"{self.name}: {len(bound)} bounds for {len(self.entries)} entries")
        pairs = zip(self.lows, self.highs, strict=True)
        if not all(-FINITE_MAX <= lo <= hi <= FINITE_MAX for lo, hi in pairs):
            raise ValueError(f"{self.name}: bounds {self.lows} .. {self.highs} must be finite and ordered")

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


# The one table: every field of every sample kind, its units and bounds.
VALUE_RULES = {
    "joint_state": ValueRule("/joint_states", (
        Field("position", _JOINTS, _POSITION_UNITS),
        Field("velocity", _JOINTS, _VELOCITY_UNITS),
        Field("effort", _JOINTS, _EFFORT_UNITS),
    )),
    "grf": ValueRule("/grf", (
        Field("force", _AXES, ("N",) * 3),
        Field("torque", _AXES, ("N·m",) * 3),
    )),
    "reference": ValueRule("/reference", (
        Field("positions", _JOINTS, _POSITION_UNITS),
        Field("velocities", _JOINTS, _VELOCITY_UNITS),
        Field("accelerations", _JOINTS, ("m/s²", "rad/s²", "rad/s²")),
    )),
    "command": ValueRule("command", (
        Field("effort", _JOINTS, _EFFORT_UNITS),
    )),
    "controller_state": ValueRule("/controller/state", (
        Field("data", CONTROLLER_STATE_FIELDS, _controller_state_units()),
    )),
}
