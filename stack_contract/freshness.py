"""Stamps from the future: the one rule every reader of the contract's stamped topics applies.

A reader follows its plant's clock: the newest stamp of the plant's own stream (for the
controller and the offline analysis /joint_states, for the reference node what it follows),
and the wall time it arrived (offline: the bag's log time, the recorder's reception time).
A message stamped more than a bound plus the wall time since then ahead of that clock is
**from the future**: rejected (``future_stamp``) and counted, it moves nothing, neither the
clock nor what the reader keeps. The wall-time allowance covers a plant that paused (a rig
link that lost packets, a stalled machine); in lockstep the plant advances one sample at a
time, however fast. Before the plant's first message the clock stands at sample 0 (t = 0,
where every trial starts) with no allowance.

The bounds (:mod:`stack_contract.rules`): a state or GRF :data:`FUTURE_BOUND_S`; a
/reference :data:`REFERENCE_WINDOW_SAMPLES` (it is published ahead of the plant); what the
reference node follows, its look-ahead.

A plant whose own stream really jumps further (a reader whose reception times bunched
together, a recorder that stalled) is followed again once :data:`ADOPT_AFTER` messages in a
row continue from the jump while nothing arrives within the bound of the old clock: a
forged message beside a live plant is never adopted, a plant that jumped costs a few
rejected messages.

Pure (no rclpy): the nodes call :meth:`PlantClock.offer` / :meth:`PlantClock.check` per
message, the analysis :meth:`PlantClock.offer_many` / :meth:`PlantClock.check_many` per batch
(the same rule on arrays; a batch with a message from the future goes one at a time).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .rules import FUTURE_BOUND_S, FUTURE_STAMP, MessageRejected

ADOPT_AFTER = 5  # messages in a row that continue a jump of the plant's own stream


@dataclass
class _Jump:
    """A run of the plant's own messages beyond the bound, each continuing the one before."""

    newest_ns: int
    at_s: float
    count: int


class PlantClock:
    """One reader's view of its plant's clock (stamps in ns, wall times in s)."""

    def __init__(self, bound_s: float = FUTURE_BOUND_S, adopt_after: int = ADOPT_AFTER) -> None:
        if not (math.isfinite(bound_s) and bound_s > 0) or adopt_after < 1:
            raise ValueError(f"PlantClock bound_s must be > 0 and adopt_after >= 1, got {bound_s!r}, "
                             f"{adopt_after!r}")
        self.bound_ns = int(round(bound_s * 1e9))
        self.adopt_after = adopt_after
        self.newest_ns = 0  # sample 0 until the plant's first message
        self.at_s: float | None = None  # when the plant's newest message arrived
        self.jumps_adopted = 0
        self._jump: _Jump | None = None
        self._history: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # of the last offer_many
        self._before_history: tuple[int, float | None] = (0, None)

    # --- one message at a time (the nodes) ------------------------------------------------------
    def excess_ns(self, stamp_ns: int, now_s: float, bound_ns: int | None = None) -> int:
        """How far ``stamp_ns`` lies beyond what may come now (> 0: from the future)."""
        bound = self.bound_ns if bound_ns is None else bound_ns
        waited = 0.0 if self.at_s is None else max(0.0, now_s - self.at_s)
        return stamp_ns - self.newest_ns - bound - int(waited * 1e9)

    def check(self, stamp_ns: int, now_s: float, what: str, bound_s: float | None = None
              ) -> MessageRejected | None:
        """A message of another stream (a GRF, a reference): None if it may be used, else why not.
        It moves nothing."""
        bound = self.bound_ns if bound_s is None else int(round(bound_s * 1e9))
        excess = self.excess_ns(stamp_ns, now_s, bound)
        return None if excess <= 0 else self._rejection(what, stamp_ns, excess, bound)

    def offer(self, stamp_ns: int, now_s: float, what: str) -> MessageRejected | None:
        """A message of the plant's own stream: None and the clock moved on (or kept, for an
        older stamp), or the rejection of a stamp from the future."""
        excess = self.excess_ns(stamp_ns, now_s)
        if excess <= 0:
            if stamp_ns >= self.newest_ns:
                self.newest_ns, self.at_s = stamp_ns, now_s
            self._jump = None  # the plant's stream is alive where it was
            return None
        jump = self._jump
        if jump is not None and jump.newest_ns < stamp_ns <= jump.newest_ns + self.bound_ns + int(
                max(0.0, now_s - jump.at_s) * 1e9):
            jump.newest_ns, jump.at_s, jump.count = stamp_ns, now_s, jump.count + 1
        else:
            jump = self._jump = _Jump(stamp_ns, now_s, 1)
        if jump.count >= self.adopt_after:  # the plant's stream goes on from there
            self.newest_ns, self.at_s, self._jump = stamp_ns, now_s, None
            self.jumps_adopted += 1
            return None
        return self._rejection(what, stamp_ns, excess, self.bound_ns)

    def follow(self, stamp_ns: int, now_s: float) -> None:
        """The plant itself says its clock is at ``stamp_ns`` (composed, in this process: no
        stamp to doubt, and a jump is the plant's, a rig's lost states among them). It moves
        the clock there, never back."""
        if stamp_ns >= self.newest_ns:
            self.newest_ns, self.at_s = stamp_ns, now_s
        self._jump = None

    def _rejection(self, what: str, stamp_ns: int, excess_ns: int, bound_ns: int) -> MessageRejected:
        return MessageRejected(FUTURE_STAMP, f"{what} stamped {stamp_ns * 1e-9:.6f} s, "
                               f"{excess_ns * 1e-9:.6g} s beyond its bound ({bound_ns * 1e-9:g} s, plus "
                               f"the wall time since the plant's newest message) ahead of the plant's "
                               f"clock at {self.newest_ns * 1e-9:.6f} s")

    # --- a batch at a time (the analysis) ---------------------------------------------------------
    def offer_many(self, stamps_ns: np.ndarray, times_s: np.ndarray, what: str
                   ) -> tuple[np.ndarray, list[tuple[int, MessageRejected]]]:
        """:meth:`offer` for each message in order: (accepted mask, [(i, rejection)]). Keeps the
        clock after each message for :meth:`check_many` (until the next call)."""
        stamps = np.asarray(stamps_ns, dtype=np.int64)
        times = np.asarray(times_s, dtype=np.float64)
        n = len(stamps)
        self._before_history = (self.newest_ns, self.at_s)
        if n == 0:
            self._history = (times, stamps, times)
            return np.ones(0, dtype=bool), []
        # The common case: every message within the bound of the clock the ones before it set.
        newest = np.maximum.accumulate(np.concatenate([[self.newest_ns], stamps]))
        top = stamps >= newest[:-1]  # this message is (at) the newest: the clock's time moves
        last_top = np.maximum.accumulate(np.where(top, np.arange(n), -1))
        before = np.concatenate([[-1], last_top[:-1]])
        start_at = np.nan if self.at_s is None else self.at_s
        at_before = np.where(before >= 0, times[np.maximum(before, 0)], start_at)
        waited = np.where(np.isnan(at_before), 0.0, np.maximum(0.0, times - at_before))
        future = stamps - newest[:-1] > self.bound_ns + (waited * 1e9).astype(np.int64)
        if self._jump is None and not future.any():
            at_after = np.where(last_top >= 0, times[np.maximum(last_top, 0)], start_at)
            self._history = (times, newest[1:], at_after)
            self.newest_ns = int(newest[-1])
            if last_top[-1] >= 0:
                self.at_s = float(times[last_top[-1]])
            return np.ones(n, dtype=bool), []
        accepted = np.ones(n, dtype=bool)
        rejected = []
        hist_newest = np.empty(n, dtype=np.int64)
        hist_at = np.empty(n)
        for i in range(n):
            why = self.offer(int(stamps[i]), float(times[i]), what)
            if why is not None:
                accepted[i] = False
                rejected.append((i, why))
            hist_newest[i] = self.newest_ns
            hist_at[i] = np.nan if self.at_s is None else self.at_s
        self._history = (times, hist_newest, hist_at)
        return accepted, rejected

    def check_many(self, stamps_ns: np.ndarray, times_s: np.ndarray, what: str, bound_s: float | None = None
                   ) -> tuple[np.ndarray, list[tuple[int, MessageRejected]]]:
        """:meth:`check` for each message, against the clock as it stood when the message
        arrived (the plant's messages of the last :meth:`offer_many` by arrival time)."""
        stamps = np.asarray(stamps_ns, dtype=np.int64)
        times = np.asarray(times_s, dtype=np.float64)
        bound = self.bound_ns if bound_s is None else int(round(bound_s * 1e9))
        newest0, at0 = self._before_history if self._history is not None else (self.newest_ns, self.at_s)
        newest = np.full(len(stamps), newest0, dtype=np.int64)
        at = np.full(len(stamps), np.nan if at0 is None else at0)
        if self._history is not None and len(self._history[0]):
            hist_t, hist_newest, hist_at = self._history
            order = np.argsort(hist_t, kind="stable")
            where = np.searchsorted(hist_t[order], times, side="right") - 1
            known = where >= 0
            newest[known] = hist_newest[order][where[known]]
            at[known] = hist_at[order][where[known]]
        waited = np.where(np.isnan(at), 0.0, np.maximum(0.0, times - at))
        excess = stamps - newest - bound - (waited * 1e9).astype(np.int64)
        bad = np.flatnonzero(excess > 0)
        if len(bad) == 0:
            return np.ones(len(stamps), dtype=bool), []
        ok = np.ones(len(stamps), dtype=bool)
        ok[bad] = False
        saved = self.newest_ns
        rejected = []
        for i in bad:
            self.newest_ns = int(newest[i])  # the detail names the clock the message met
            rejected.append((int(i), self._rejection(what, int(stamps[i]), int(excess[i]), bound)))
        self.newest_ns = saved
        return ok, rejected
