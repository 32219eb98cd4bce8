"""The bridge's safety layer, in front of the rig (pure, no rclpy, no sockets).

A stateful object fed with the controller's commands and the rig's states, asked once
per rig period what effort may go to the rig. Its rules, in order of precedence:

1. **Position limits** (latched): a joint outside [lower, upper] sets a latched fault;
   the output is zero effort until ``reset`` succeeds (only with every joint back inside).
2. **Command watchdog**: no valid command for ``watchdog_s`` (default 10 ms) → zero
   effort (``watchdog_mode="zero"``) or pure damping −D q̇ (``"damping"``) from the next
   period on; it resumes only on a command received after the trip.
3. **Command validation**: a command that is not 3 finite numbers is rejected and
   counted; the previous valid command stays in force until the watchdog expires.
4. **Effort limits**: per joint |u| ≤ limit; ``effort_mode="clamp"`` clamps the command
   (and counts it), ``"reject"`` refuses the whole command (rule 3 applies).

The rig's packets (sessions, sequence windows, a silent rig) are checked by the link
(:mod:`hardware_bridge.link`). Every counter is in ``status()``, which the bridge
publishes on /diagnostics.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import numpy as np

from prosthesis_core.bounds import bounded, check_fields

JOINTS = ("hip_vertical", "thigh", "knee")
EFFORT_MODES = ("clamp", "reject")
WATCHDOG_MODES = ("zero", "damping")


_FALL = ("a released leg falls its 0.5 m hip travel in 0.32 s (free fall), so the link's checks "
         "act within a tenth of a second")


@dataclass(frozen=True)
class SafetyConfig:
    """Limits in joint units: effort N | N·m, positions m | rad, damping N·s/m | N·m·s/rad.

    The defaults leave the paper's 4 s trial untouched (its peaks: 3752 N, 201 N·m,
    145 N·m; q1 ∈ ±0.02 m, q2 ∈ [1.13, 1.73], q3 ∈ [0.09, 1.14] rad) and stop a leg that
    runs away from it. The ranges: :mod:`prosthesis_core.bounds`.
    """

    effort_limit: tuple[float, float, float] = bounded(
        (5000.0, 300.0, 250.0), low=0, low_open=True, high=1e4, unit="N | N·m", length=3,
        why="per joint |u| <= limit; above 1e4 N, N·m no rig of this class is built")
    effort_mode: str = "clamp"
    position_lower: tuple[float, float, float] = bounded(
        (-0.15, 0.5, -0.2), low=-7, high=7, unit="m | rad", length=3,
        why="joint positions: the hip travels ±0.5 m, an angle stays within a turn (2π) of 0")
    position_upper: tuple[float, float, float] = bounded(
        (0.15, 2.4, 2.0), low=-7, high=7, unit="m | rad", length=3,
        why="joint positions: the hip travels ±0.5 m, an angle stays within a turn (2π) of 0")
    watchdog_s: float = bounded(0.010, low=0, low_open=True, high=0.1, unit="s", why=_FALL)
    watchdog_mode: str = "zero"
    damping: tuple[float, float, float] = bounded(
        (200.0, 5.0, 2.0), low=0, high=1e4, unit="N·s/m | N·m·s/rad", length=3,
        why="the watchdog's damping hold −D q̇; >= 0 takes energy out, 1e4 is 50x the default")
    stale_state_s: float = bounded(0.010, low=0, low_open=True, high=0.1, unit="s", why=_FALL)

    def __post_init__(self) -> None:
        check_fields(self)
        if any(lo >= hi for lo, hi in zip(self.position_lower, self.position_upper, strict=True)):
            raise ValueError(f"SafetyConfig.position_lower {list(self.position_lower)} must be below "
                             f"position_upper {list(self.position_upper)} for every joint")
        if self.effort_mode not in EFFORT_MODES:
            raise ValueError(f"SafetyConfig.effort_mode must be one of {EFFORT_MODES}, "
                             f"got {self.effort_mode!r}")
        if self.watchdog_mode not in WATCHDOG_MODES:
            raise ValueError(f"SafetyConfig.watchdog_mode must be one of {WATCHDOG_MODES}, "
                             f"got {self.watchdog_mode!r}")


@dataclass(frozen=True)
class SafeOutput:
    """What may be sent to the rig now, and why (``reason`` is "ok" when the command passes)."""

    effort: tuple[float, float, float]
    reason: str  # ok | no_command | watchdog | position_limit

    @property
    def safe_hold(self) -> bool:
        return self.reason != "ok"


class SafetyLayer:
    """Command validation, effort and position limits, and the command watchdog.

    Times are seconds on one monotonic clock, passed in by the caller (so tests are exact).
    Three joints in plain floats: it runs twice a rig period on the composed loop's thread,
    and NumPy's per-call overhead on 3-vectors was ~50 µs of each period there.
    """

    def __init__(self, config: SafetyConfig = SafetyConfig()) -> None:
        self.config = config
        self._limit = tuple(float(v) for v in config.effort_limit)
        self._lower = tuple(float(v) for v in config.position_lower)
        self._upper = tuple(float(v) for v in config.position_upper)
        self._damping = tuple(float(v) for v in config.damping)
        self._command = (0.0, 0.0, 0.0)
        self._last_command_s: float | None = None
        self._dq = (0.0, 0.0, 0.0)
        self.latched: str | None = None  # description of the latched fault, None if clear
        self.watchdog_tripped = False
        self.rejected: Counter[str] = Counter()
        self.clamped = [0, 0, 0]
        self.accepted = 0
        self.watchdog_trips = 0
        self.position_faults = 0
        self.other_faults = 0
        self.resets = 0

    # --- inputs -------------------------------------------------------------------------
    def on_command(self, values, now_s: float) -> str:
        """A command from the controller. Returns "ok", "clamped" or the rejection reason."""
        try:
            arr = np.asarray(values, dtype=np.float64)
        except (TypeError, ValueError):
            return self._reject("not_numeric")
        if arr.ndim != 1:
            return self._reject("not_numeric")
        if arr.shape != (3,):
            return self._reject("wrong_length")
        u = arr.tolist()
        if not all(map(math.isfinite, u)):
            return self._reject("non_finite")
        over = [abs(x) > limit for x, limit in zip(u, self._limit, strict=True)]
        if any(over):
            if self.config.effort_mode == "reject":
                return self._reject("over_limit")
            for j, beyond in enumerate(over):
                if beyond:
                    self.clamped[j] += 1
            u = [min(max(x, -limit), limit) for x, limit in zip(u, self._limit, strict=True)]
        self._command = tuple(u)
        self._last_command_s = now_s
        self.watchdog_tripped = False
        self.accepted += 1
        return "clamped" if any(over) else "ok"

    def on_state(self, q, dq) -> bool:
        """A rig state; returns False (and latches a fault) if a joint is outside its limits."""
        self._dq = tuple(float(v) for v in dq)
        j = self._outside(q)
        if j is not None:
            if self.latched is None:
                self.position_faults += 1
                self.latched = (f"{JOINTS[j]} at {float(q[j]):.4g} outside "
                                f"[{self._lower[j]:.4g}, {self._upper[j]:.4g}]")
            return False
        return True

    def _outside(self, q) -> int | None:
        """The first joint outside its limits (a non-finite position is), or None."""
        for j, (x, lower, upper) in enumerate(zip(q, self._lower, self._upper, strict=True)):
            if not lower <= x <= upper:  # False for NaN too
                return j
        return None

    # --- output -------------------------------------------------------------------------
    def output(self, now_s: float) -> SafeOutput:
        """The effort allowed now: the command, or the safe hold with its reason."""
        if self.latched is not None:
            return SafeOutput((0.0, 0.0, 0.0), "position_limit")
        if self._last_command_s is None:
            return SafeOutput((0.0, 0.0, 0.0), "no_command")
        if self.watchdog_tripped or now_s - self._last_command_s > self.config.watchdog_s:
            if not self.watchdog_tripped:
                self.watchdog_trips += 1
                self.watchdog_tripped = True
            if self.config.watchdog_mode == "damping":
                u = tuple(min(max(-d * v, -limit), limit)
                          for d, v, limit in zip(self._damping, self._dq, self._limit, strict=True))
                return SafeOutput(u, "watchdog")
            return SafeOutput((0.0, 0.0, 0.0), "watchdog")
        return SafeOutput(self._command, "ok")

    def reject(self, reason: str) -> str:
        """Count a command refused before it got here (e.g. bad joint labels)."""
        return self._reject(reason)

    def latch(self, description: str) -> None:
        """Latch a fault from outside the position rule (e.g. a rig restart)."""
        if self.latched is None:
            self.latched = description
            self.other_faults += 1

    def reset(self, q) -> tuple[bool, str]:
        """Clear a latched position fault, if every joint is back inside its limits."""
        if self.latched is None:
            return True, "no latched fault"
        j = self._outside(q)
        if j is not None:
            return False, (f"refused: {JOINTS[j]} still at {float(q[j]):.4g}, outside "
                           f"[{self._lower[j]:.4g}, {self._upper[j]:.4g}]")
        cleared = self.latched
        self.latched = None
        # A reset never re-arms an old command: the output resumes on a fresh one.
        self._last_command_s = None
        self._command = (0.0, 0.0, 0.0)
        self.resets += 1
        return True, f"cleared: {cleared}"

    def status(self) -> dict[str, str]:
        """Counters and state for /diagnostics (all values strings)."""
        out = {"latched_fault": self.latched or "none",
               "watchdog_tripped": str(self.watchdog_tripped).lower(),
               "watchdog_trips": str(self.watchdog_trips),
               "position_faults": str(self.position_faults),
               "other_faults": str(self.other_faults),
               "fault_resets": str(self.resets),
               "commands_accepted": str(self.accepted),
               "commands_rejected": str(sum(self.rejected.values()))}
        for reason, n in sorted(self.rejected.items()):
            out[f"commands_rejected.{reason}"] = str(n)
        for j, name in enumerate(JOINTS):
            out[f"effort_clamped.{name}"] = str(self.clamped[j])
        return out

    def _reject(self, reason: str) -> str:
        self.rejected[reason] += 1
        return reason
