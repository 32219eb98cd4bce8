"""One fixed-rate loop for every periodic loop of the stack (no rclpy here).

:class:`FixedRateLoop` hands out ticks at the deadlines d_i = d_0 + i · period of a
monotonic clock, sleeping until each. The sim's realtime mode, the composed real-time
loop (plant and controller in one thread) and ``benchmarks/timer_floor.py`` use it, so
a missed period means the same thing in each of their reports.

What a tick that comes late does is the overrun policy (:class:`Overrun`):

* ``CATCH_UP``: every deadline gets its tick; late ones run back to back until the loop
  is on schedule again (a bare timer loop; a simulation whose every period is a sample);
* ``SKIP``: the deadlines that went by get no tick; the next tick serves the latest
  deadline that has passed, so the loop keeps its phase (a loop whose time is wall time);
* ``Overrun(catch_up_limit=n)``: catch up a stall of up to n periods, skip a longer one
  (the sim's realtime mode: a stall of seconds is not replayed as seconds of samples).

Missed periods are counted the same way under every policy: a deadline whose tick did
not start within one period of it, because its tick ran late or because it was
skipped, is one missed period. A stall of L seconds therefore costs floor(L / period)
missed periods whichever the policy, and a 300 ms stall at 1 kHz counts 300, not one.

A stall is one event however many periods it covers: the loop, on schedule (its previous
tick started within a period of its deadline), finds the deadline due a period or more
past. ``stalls`` counts them, the same under every policy; a caller that must tell its own
stalls from other delays (the rig emulator) reads them off ``Tick.behind``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass


@dataclass(frozen=True)
class Overrun:
    """How many periods late a tick may be and still run (catch up); beyond, skip.

    ``catch_up_limit`` None: always catch up; 0: always skip to the latest deadline."""

    catch_up_limit: int | None = None

    def __post_init__(self) -> None:
        limit = self.catch_up_limit
        if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int) or limit < 0):
            raise ValueError(f"catch_up_limit must be None or an integer >= 0, got {limit!r}")

    def describe(self) -> str:
        if self.catch_up_limit is None:
            return "catch up every period"
        if self.catch_up_limit == 0:
            return "skip to the next deadline"
        return f"catch up to {self.catch_up_limit} periods, skip a longer stall"


CATCH_UP = Overrun(None)
SKIP = Overrun(0)


@dataclass(frozen=True)
class Tick:
    """One tick: the deadline it serves and when it started (ns on the loop's clock)."""

    index: int  # i of the deadline d_i served (0: the start)
    deadline_ns: int
    start_ns: int  # when next() returned it
    skipped: int  # deadlines just before this one that got no tick (each a missed period)
    period_ns: int
    stall: bool = False  # this tick found the loop, on schedule until now, a period or more behind

    @property
    def behind(self) -> int:
        """Whole periods the loop woke after the deadline that was due (0: on schedule)."""
        return self.wake_lateness_ns // self.period_ns

    @property
    def lateness_ns(self) -> int:
        return self.start_ns - self.deadline_ns

    @property
    def wake_lateness_ns(self) -> int:
        """How late the loop woke against the deadline that was due (before any skip)."""
        return self.start_ns - self.deadline_ns + self.skipped * self.period_ns

    @property
    def late(self) -> bool:
        """Started a period or more after its deadline: its own period was missed."""
        return self.lateness_ns >= self.period_ns


class FixedRateLoop:
    """Ticks at a fixed rate on ``clock_ns`` (default ``time.monotonic_ns``).

    ``sleep(seconds)`` waits (default ``time.sleep``; a test passes a fake clock's). The
    first :meth:`next` serves deadline 0 = the time of :meth:`start` (or of the first
    call). Counters: ``ticks``, ``missed_periods``, ``skipped_periods``, ``late_ticks``,
    ``stalls``, ``max_lateness_ns`` (the worst wake-up against the deadline that was due).
    """

    def __init__(self, rate_hz: float, overrun: Overrun = CATCH_UP, *, clock_ns=time.monotonic_ns,
                 sleep=time.sleep) -> None:
        if isinstance(rate_hz, bool) or not isinstance(rate_hz, (int, float)) or not rate_hz > 0 \
                or rate_hz == float("inf"):
            raise ValueError(f"rate_hz must be a finite number > 0, got {rate_hz!r}")
        if not isinstance(overrun, Overrun):
            raise TypeError(f"overrun must be an Overrun, got {overrun!r}")
        self.period_ns = int(round(1e9 / rate_hz))
        if self.period_ns < 1:
            raise ValueError(f"rate_hz {rate_hz!r} gives a period under 1 ns")
        self.overrun = overrun
        self._clock_ns = clock_ns
        self._sleep = sleep
        self._origin_ns: int | None = None
        self._next_index = 0
        self.ticks = 0
        self.missed_periods = 0
        self.skipped_periods = 0
        self.late_ticks = 0
        self.stalls = 0
        self.max_lateness_ns = 0
        self._on_schedule = True  # the previous tick started within a period of its deadline

    @property
    def started(self) -> bool:
        return self._origin_ns is not None

    def start(self, at_ns: int | None = None) -> None:
        """Deadline 0 at ``at_ns`` (default: now). Restarting re-phases the schedule."""
        self._origin_ns = self._clock_ns() if at_ns is None else int(at_ns)
        self._next_index = 0
        self._on_schedule = True

    def deadline_ns(self, index: int) -> int:
        return self._origin_ns + index * self.period_ns

    def next(self) -> Tick:
        """Sleep until the next deadline (not at all when it has passed) and return its tick,
        or, under the policy, the tick of a later deadline when the loop fell behind."""
        if self._origin_ns is None:
            self.start()
        index = self._next_index
        deadline = self.deadline_ns(index)
        now = self._clock_ns()
        while now < deadline:
            self._sleep((deadline - now) * 1e-9)
            now = self._clock_ns()
        behind = (now - deadline) // self.period_ns  # whole periods late
        skipped = 0
        limit = self.overrun.catch_up_limit
        if behind >= 1 and limit is not None and behind > limit:
            skipped = behind  # serve the latest deadline that has passed, on its phase
            index += skipped
            deadline = self.deadline_ns(index)
        stall = behind >= 1 and self._on_schedule
        tick = Tick(index, deadline, now, skipped, self.period_ns, stall)
        self._next_index = index + 1
        self._on_schedule = not tick.late
        self.ticks += 1
        self.stalls += stall
        self.skipped_periods += skipped
        self.missed_periods += skipped
        if tick.late:
            self.late_ticks += 1
            self.missed_periods += 1
        if tick.wake_lateness_ns > self.max_lateness_ns:
            self.max_lateness_ns = tick.wake_lateness_ns
        return tick

    def stats(self) -> dict:
        return {"ticks": self.ticks, "missed_periods": self.missed_periods,
                "skipped_periods": self.skipped_periods, "late_ticks": self.late_ticks,
                "stalls": self.stalls, "max_lateness_us": self.max_lateness_ns * 1e-3,
                "overrun": self.overrun.describe()}
