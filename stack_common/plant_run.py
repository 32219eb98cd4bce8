"""What every plant node decides about its trial, apart from ROS: the start-up hand-shake,
the state/answer pairing, the counters and the summary.

A plant (the simulated leg, a rig behind the hardware bridge) publishes sample k and
waits, or does not wait, for the command answering it. The rules here are the same
for each, so their reports mean the same:

* :class:`StartGate`: sample 0 goes out only when the plant's readers are matched and
  ``settle_s`` more have passed (the readers' side of discovery), or the wait times out;
* :class:`PlantRun`: the trial's wall clock starts with the answer to sample 0 (a slow
  discovery at start-up is not part of the real-time factor); the state→command latency
  of sample 0 is that hand-shake (``first_answer_ms``), not the loop's; a command pairs
  with its state in arrival order in lockstep (one command per state), and by the sample
  ``/controller/state`` names when commands carry no stamp (realtime); the summary and
  the /diagnostics values have the keys the launch summary and the analysis read, the
  plant's own entries (a rig's link and safety layer) added to them.
"""

from __future__ import annotations

import math
from collections import deque
from typing import NamedTuple

import numpy as np

from .diagnostics import ERROR, OK, WARN, LatencyStats, RateMeter, RejectCounter, SentStates

WAIT, START, TIMED_OUT = "wait", "start", "timed_out"


class PlantSample(NamedTuple):
    """Sample k as a plant measured it (what /joint_states and /grf carry)."""

    k: int
    state: np.ndarray  # (6,) q [m, rad, rad], q̇
    effort: np.ndarray  # (3,) applied over the period that ended at k
    grf: tuple[float, float]  # Fx, Fz (N), Eqs. 3–4


class StartGate:
    """When sample 0 may go out: ``poll(matched, now)`` → WAIT, START or TIMED_OUT."""

    def __init__(self, started_waiting: float, timeout_s: float, settle_s: float) -> None:
        self._since = started_waiting
        self._timeout_s = timeout_s
        self._settle_s = settle_s
        self._matched_at: float | None = None

    def poll(self, matched: bool, now: float) -> str:
        if not matched:
            return TIMED_OUT if now - self._since > self._timeout_s else WAIT
        if self._matched_at is None:
            self._matched_at = now
        return START if now - self._matched_at >= self._settle_s else WAIT


class PlantRun:
    """The counters and clocks of one plant's trial. Times are ``time.perf_counter()``
    seconds. Thread-safe where a realtime loop and the executor share it: the loop adds,
    the executor reads (plain counters, and LatencyStats has its own lock).

    ``log_warning``: rejected commands are counted here (``rejects``) and logged through
    it; None: the plant counts its own (the hardware bridge's safety layer). ``ticks``:
    the plant keeps period deadlines of its own (the sim's loop), whose lateness is
    reported; a bridge is paced by its rig and has none.
    """

    def __init__(self, node_name: str, mode: str, rate_hz: float, log_warning=None, *,
                 ticks: bool = True) -> None:
        self.node_name = node_name
        self.mode = mode
        self.rate_hz = rate_hz
        self.ticks = ticks
        self.rejects = RejectCounter(log_warning) if log_warning is not None else None
        self.latency = LatencyStats()  # state → command, samples 1 on
        self.tick_lateness = LatencyStats()  # realtime: each tick's wake-up against its deadline
        self.steps = 0  # periods the plant has advanced (a sim: the current sample's index)
        self.step_rate = RateMeter()
        self.missed_periods = 0
        self.late_commands = 0
        self.commands_received = 0
        self.max_tick_lateness_s = 0.0
        self.first_answer_s: float | None = None
        self.started = False
        self.finished = False
        self.exit_code = 0
        self.extra: dict = {}  # plant-specific summary entries (the composed loop's, a rig's)
        self._t_start = 0.0
        self._t_end: float | None = None
        self._trial_clock_running = False
        self._lockstep_sent: deque[tuple[int, float]] = deque()
        self._sent = SentStates()

    # --- the trial clock ----------------------------------------------------------------
    def begin(self, now: float) -> None:
        """Sample 0 goes out now."""
        self.started = True
        self._t_start = now

    def trial_clock_starts(self, now: float) -> None:
        """The answer to sample 0 arrived (once; later calls do nothing)."""
        if self.started and not self._trial_clock_running:
            self._trial_clock_running = True
            self._t_start = now

    @property
    def started_at(self) -> float:
        """When sample 0 went out, or (once running) when the trial clock started."""
        return self._t_start

    @property
    def trial_clock_running(self) -> bool:
        return self._trial_clock_running

    def log_with(self, log_warning) -> None:
        """Rejections logged through ``log_warning`` from now on (the composed loop: off its thread)."""
        self.rejects = RejectCounter(log_warning)

    def end(self, code: int, now: float) -> bool:
        """The run is over (the first call wins); False when it already was."""
        if self.finished:
            return False
        self.finished = True
        self.exit_code = code
        self._t_end = now
        return True

    # --- pairing states with their answers ------------------------------------------------
    def stepped(self, to: int | None = None) -> None:
        """The plant advanced one period, or to ``to`` periods (a rig's sample numbers jump
        over the periods it missed)."""
        self.steps = self.steps + 1 if to is None else to
        self.step_rate.tick()

    def published(self, k: int, now: float) -> None:
        if self.mode == "lockstep":
            self._lockstep_sent.append((k, now))
        else:
            self._sent.published(k, now)

    def command_arrived(self, now: float) -> None:
        """A command arrived: in lockstep it answers the oldest unanswered state."""
        self.trial_clock_starts(now)
        self.commands_received += 1
        if self.mode == "lockstep" and self._lockstep_sent:
            k, sent = self._lockstep_sent.popleft()
            self.answered_after(k, now - sent)

    def answered(self, k: int, command_arrived: float) -> None:
        """Realtime: /controller/state says a command answered sample k."""
        latency = self._sent.answered(k, command_arrived)
        if latency is not None:
            self.answered_after(k, latency)

    def answered_after(self, k: int, seconds: float) -> None:
        if k == 0:
            self.first_answer_s = seconds
        else:
            self.latency.add(seconds)

    def tick_was_late(self, lateness_s: float) -> None:
        self.tick_lateness.add(max(lateness_s, 0.0))
        if lateness_s > self.max_tick_lateness_s:
            self.max_tick_lateness_s = lateness_s

    # --- reports --------------------------------------------------------------------------
    def _reports_tick_lateness(self) -> bool:
        return self.ticks and self.mode == "realtime"

    def summary(self, now: float, plant: dict | None = None) -> dict:
        """The trial's report; ``plant``: the plant's own entries, before ``extra``."""
        wall = ((self._t_end if self._t_end is not None else now) - self._t_start) if self.started else 0.0
        sim_time = self.steps / self.rate_hz
        out = {"node": self.node_name, "mode": self.mode, "steps": self.steps,
               "sim_time_s": sim_time, "wall_time_s": wall,
               "real_time_factor": sim_time / wall if wall > 0 else float("nan"),
               "missed_periods": self.missed_periods, "late_commands": self.late_commands}
        if self.ticks:
            out["max_tick_lateness_us"] = self.max_tick_lateness_s * 1e6
        out["first_answer_ms"] = None if self.first_answer_s is None else self.first_answer_s * 1e3
        if self.rejects is not None:
            out["rejected"] = dict(self.rejects.counts)
        out.update(self.latency.percentiles_us())
        if self._reports_tick_lateness():
            out.update({f"tick_lateness_{key}": value
                        for key, value in self.tick_lateness.percentiles_us().items()})
        return {**out, **(plant or {}), **self.extra}

    def status(self) -> tuple[int, str]:
        """(diagnostic level, message) of the run so far."""
        rejected = self.rejects.total if self.rejects is not None else 0
        level = WARN if (rejected or self.missed_periods or self.late_commands) else OK
        if self.exit_code:
            level = ERROR
        state = "finished" if self.finished else ("running" if self.started else "waiting for the controller")
        return level, state

    def diagnostic_values(self, now: float, final: bool = False, plant: dict | None = None) -> dict:
        """The /diagnostics values (strings); ``plant``: the plant's own, before ``extra``."""
        s = self.summary(now)
        values = {"mode": s["mode"], "steps": s["steps"], "sim_time_s": f"{s['sim_time_s']:.6f}",
                  "wall_time_s": f"{s['wall_time_s']:.6f}", "step_rate_hz": f"{self.step_rate.rate():.1f}",
                  "real_time_factor": f"{s['real_time_factor']:.4f}",
                  "missed_periods": s["missed_periods"], "late_commands": s["late_commands"]}
        if self.ticks:
            values["max_tick_lateness_us"] = f"{s['max_tick_lateness_us']:.1f}"
        values["first_answer_ms"] = "" if s["first_answer_ms"] is None else f"{s['first_answer_ms']:.3f}"
        values.update(self.latency.values("state_to_command_latency", s))  # the summary's percentiles
        if self._reports_tick_lateness():
            values.update(self.tick_lateness.values(
                "tick_lateness", {key: s[f"tick_lateness_{key}"] for key in ("p50_us", "p99_us", "max_us")}))
        values.update(plant or {})
        values.update({k: (f"{v:.6g}" if isinstance(v, float) and math.isfinite(v) else str(v))
                       for k, v in self.extra.items()})
        if self.rejects is not None:
            values.update(self.rejects.values())
        values["final"] = str(final).lower()
        return values
