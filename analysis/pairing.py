"""Samples paired by stamp: the parts of sample k from several topics joined into one row.

Sample k is the ``/joint_states`` message with stamp t_k (x_k), the ``/reference``
message with stamp t_k (r_k), the ``/controller/state`` message with t_s = t_k (the
effort u_k computed for x_k, and qr, s, s∆, p̂, T̂e) and the ``/grf`` message with stamp
t_k (INTERFACES.md). The order in which the parts reached the recorder does not matter.
:class:`SamplePairer` holds the samples still waiting for a part and hands finished
ones, in order of k, to a sink; a sample still incomplete :data:`PAIRING_WINDOW`
samples behind the newest one seen is given up on (a lost message, not a late one).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from stack_contract.names import CONTROLLER_STATE_SLICES

# One row per sample: [t, x(6), r(9), u(3), grf Fx Fz (2), qr(3), dqr(3), s(3), s∆(3), p̂(8), T̂e(3),
# u applied (3)]; u is the effort Table II uses (the command, or the applied effort).
COLUMNS = {"t": slice(0, 1), "x": slice(1, 7), "ref": slice(7, 16), "u": slice(16, 19),
           "grf": slice(19, 21), "qr": slice(21, 24), "dqr": slice(24, 27), "s": slice(27, 30),
           "s_delta": slice(30, 33), "p_hat": slice(33, 41), "te_hat": slice(41, 44),
           "u_applied": slice(44, 47)}
ROW = 47
PAIRING_WINDOW = 5000  # samples: a sample still incomplete this far behind the newest is given up

# The parts of a sample (bits of its flags).
X, REF, STATE, GRF, APPLIED = 1, 2, 4, 8, 16
# Where the /controller/state quantities go in the row: qr..p̂ and T̂e keep their order.
_STATE_RUN = CONTROLLER_STATE_SLICES["qr"].start, CONTROLLER_STATE_SLICES["p_hat"].stop
assert COLUMNS["p_hat"].stop - COLUMNS["qr"].start == _STATE_RUN[1] - _STATE_RUN[0]


@dataclass
class Completeness:
    """What became of every sample from the first seen on."""

    paired: int = 0  # with state, reference and controller state (or applied effort)
    incomplete: int = 0  # lacked a part and were skipped (up to the last state seen)
    reference_only: int = 0  # a reference published ahead of a run that ended: expected
    late: int = 0  # messages that came after their sample was closed
    resent: int = 0  # states whose sample already had one (same stamp): ignored
    # Up to the last sample with a controller state (a state after it was never answered:
    # the run was stopped, not lost):
    missing: int = 0  # lacking a state, reference or controller state
    lost: int = 0  # of them, lacking a state or a reference (the rest were not answered)
    first_missing: int | None = None
    first_lost: int | None = None

    @property
    def unanswered(self) -> int:
        return self.missing - self.lost


class SamplePairer:
    """Joins the parts of each sample k and emits finished samples in order of k.

    ``sink(ks, rows)`` receives the complete samples (rows as :data:`COLUMNS`, t = k / rate);
    ``expects(topic)`` says whether a topic's part is worth waiting for (the bag has the
    topic); ``applied``: u_k is the effort the plant applied over [t_k, t_k+1), the
    effort of the state of k+1, instead of the controller's command for k.
    """

    def __init__(self, rate_hz: float, sink: Callable[[np.ndarray, np.ndarray], None],
                 expects: Callable[[str], bool], applied: bool = False,
                 window: int = PAIRING_WINDOW) -> None:
        self.rate_hz = rate_hz
        self.sink = sink
        self.expects = expects
        self.applied = applied
        self.window = window
        self.counts = Completeness()
        self.first_state: int | None = None  # k of the first and last /joint_states
        self.last_state: int | None = None
        self.next_k: int | None = None  # samples before it are closed
        self.max_k: int | None = None
        self._ks = np.empty(0, dtype=np.int64)  # pending samples, sorted
        self._rows = np.empty((0, ROW))
        self._flags = np.empty(0, dtype=np.uint8)
        # samples since the last one with a controller state: missing only if one follows
        self._tail = _Missing()

    # --- parts in --------------------------------------------------------------------------
    def add_states(self, ks: np.ndarray, values: np.ndarray, has_effort: np.ndarray) -> None:
        """/joint_states: ``values`` rows [q, q̇, effort]; a second state for a sample is ignored."""
        ks, values, has_effort = self._open(ks, values, has_effort)
        first = _first_of_each(ks)
        self.counts.resent += len(ks) - len(first)
        ks, values, has_effort = ks[first], values[first], has_effort[first]
        at = self._slots(ks)
        fresh = (self._flags[at] & X) == 0
        self.counts.resent += int(np.count_nonzero(~fresh))
        ks, values, has_effort, at = ks[fresh], values[fresh], has_effort[fresh], at[fresh]
        self._rows[at, COLUMNS["x"]] = values[:, :6]
        self._flags[at] |= X
        if len(ks):
            low, high = int(ks.min()), int(ks.max())
            self.first_state = low if self.first_state is None else min(self.first_state, low)
            self.last_state = high if self.last_state is None else max(self.last_state, high)
        if self.applied:
            given = has_effort & (ks > 0)
            before, effort = ks[given] - 1, values[given, 6:9]
            if self.next_k is not None:
                open_ = before >= self.next_k
                before, effort = before[open_], effort[open_]
            at = self._slots(before)
            self._rows[at, COLUMNS["u_applied"]] = effort
            self._flags[at] |= APPLIED

    def add_references(self, ks: np.ndarray, values: np.ndarray) -> None:
        """/reference: rows [qd, q̇d, q̈d]."""
        self._put(ks, values, COLUMNS["ref"], REF)

    def add_controller_states(self, ks: np.ndarray, values: np.ndarray) -> None:
        """/controller/state: rows of the 27 values in CONTROLLER_STATE_FIELDS order."""
        ks, values = self._open(ks, values)
        last = _last_of_each(ks)
        ks, values = ks[last], values[last]
        at = self._slots(ks)
        rows = self._rows
        rows[at, COLUMNS["qr"].start:COLUMNS["p_hat"].stop] = values[:, _STATE_RUN[0]:_STATE_RUN[1]]
        rows[at, COLUMNS["u"]] = values[:, CONTROLLER_STATE_SLICES["u"]]
        rows[at, COLUMNS["te_hat"]] = values[:, CONTROLLER_STATE_SLICES["te_hat"]]
        self._flags[at] |= STATE

    def add_grfs(self, ks: np.ndarray, values: np.ndarray) -> None:
        """/grf: rows [Fx, Fz]."""
        self._put(ks, values, COLUMNS["grf"], GRF)

    def _put(self, ks, values, columns: slice, bit: int) -> None:
        ks, values = self._open(ks, values)
        last = _last_of_each(ks)
        at = self._slots(ks[last])
        self._rows[at, columns] = values[last]
        self._flags[at] |= bit

    def _open(self, ks, *arrays):
        """The parts whose sample is still open; the late ones counted."""
        ks = np.asarray(ks, dtype=np.int64)
        if self.next_k is None:
            return (ks, *arrays)
        open_ = ks >= self.next_k
        self.counts.late += int(len(ks) - np.count_nonzero(open_))
        return (ks[open_], *(a[open_] for a in arrays))

    def _slots(self, ks: np.ndarray) -> np.ndarray:
        """Indices of the pending samples ``ks`` (distinct), created where missing."""
        if len(ks) == 0:
            return np.empty(0, dtype=np.int64)
        at = np.searchsorted(self._ks, ks)
        known = at < len(self._ks)
        known[known] = self._ks[at[known]] == ks[known]
        if known.all():
            return at
        new = np.sort(ks[~known])
        if len(self._ks) == 0 or new[0] > self._ks[-1]:  # the usual case: samples after all pending
            merged = np.concatenate([self._ks, new])
        else:
            merged = np.union1d(self._ks, new)
        old_at = np.searchsorted(merged, self._ks)
        rows = np.full((len(merged), ROW), np.nan)
        rows[old_at] = self._rows
        flags = np.zeros(len(merged), dtype=np.uint8)
        flags[old_at] = self._flags
        self._ks, self._rows, self._flags = merged, rows, flags
        high = int(new[-1])
        self.max_k = high if self.max_k is None else max(self.max_k, high)
        return np.searchsorted(self._ks, ks)

    # --- samples out -----------------------------------------------------------------------
    def advance(self, final: bool = False) -> None:
        """Emit every sample that is finished, or given up on, in order of k."""
        if len(self._ks) == 0:
            return
        ks, flags = self._ks, self._flags
        if self.next_k is None:
            self.next_k = int(ks[0])
        gap_start = np.concatenate([[self.next_k], ks[:-1] + 1])
        old = np.ones(len(ks), dtype=bool) if final else (self.max_k - ks > self.window)
        old_gap = np.ones(len(ks), dtype=bool) if final else (self.max_k - gap_start > self.window)
        blocked = ((gap_start < ks) & ~old_gap) | (~self._finished(flags) & ~old)
        stop = int(np.argmax(blocked)) if blocked.any() else len(ks)
        if stop == 0:
            return
        self._emit(ks[:stop], self._rows[:stop], flags[:stop], gap_start[:stop])
        self.next_k = int(ks[stop - 1]) + 1
        self._ks, self._rows, self._flags = ks[stop:], self._rows[stop:], flags[stop:]

    def finish(self) -> Completeness:
        self.advance(final=True)
        return self.counts

    def _finished(self, flags: np.ndarray) -> np.ndarray:
        """Has every part worth waiting for."""
        need = X | REF
        if self.expects("/controller/state"):
            need |= STATE
        if self.expects("/grf"):
            need |= GRF
        if self.applied:
            need |= APPLIED
        return (flags & need) == need

    def _emit(self, ks, rows, flags, gap_start) -> None:
        c = self.counts
        last_state = self.last_state

        def have(bit: int) -> np.ndarray:
            return (flags & bit) != 0

        answered = have(STATE) | (self.applied & have(APPLIED))
        paired = have(X) & have(REF) & answered
        if self.applied:
            use = have(APPLIED)
            rows[use, COLUMNS["u"]] = rows[use][:, COLUMNS["u_applied"]]
        beyond = np.ones(len(ks), dtype=bool) if last_state is None else ks > last_state
        reference_only = ~paired & have(REF) & ~have(X) & ~have(STATE) & beyond
        c.reference_only += int(np.count_nonzero(reference_only))
        c.incomplete += int(np.count_nonzero(~paired & ~reference_only))
        # samples with no message at all before each emitted one: counted up to the last state
        gaps = np.zeros(len(ks), dtype=np.int64)
        if last_state is not None:
            gaps = np.maximum(0, np.minimum(ks, last_state + 1) - gap_start)
        c.incomplete += int(gaps.sum())
        c.paired += int(np.count_nonzero(paired))
        self._count_missing(ks, ~paired & ~reference_only, ~(have(X) & have(REF)), have(STATE), gaps,
                            gap_start)
        if paired.any():
            out = rows[paired]
            out[:, 0] = ks[paired] / self.rate_hz
            self.sink(ks[paired], out)

    def _count_missing(self, ks, missing, lost, answered, gaps, gap_start) -> None:
        """Missing and lost samples for the launch summary: those before the last answered
        sample only (the ones after it wait, as the tail, for an answered sample to follow)."""
        cut = int(np.flatnonzero(answered)[-1]) + 1 if answered.any() else 0
        before = _Missing.of(ks[:cut], missing[:cut], lost[:cut], gaps[:cut], gap_start[:cut])
        after = _Missing.of(ks[cut:], missing[cut:], lost[cut:], gaps[cut:], gap_start[cut:])
        if cut == 0:
            self._tail = self._tail.then(after)
            return
        counted = self._tail.then(before)
        c = self.counts
        c.missing += counted.missing
        c.lost += counted.lost
        c.first_missing = counted.first_missing if c.first_missing is None else c.first_missing
        c.first_lost = counted.first_lost if c.first_lost is None else c.first_lost
        self._tail = after


@dataclass(frozen=True)
class _Missing:
    """Missing samples of a stretch of k: how many, how many lost, the first of each."""

    missing: int = 0
    lost: int = 0
    first_missing: int | None = None
    first_lost: int | None = None

    @classmethod
    def of(cls, ks, missing, lost, gaps, gap_start) -> _Missing:
        """Emitted samples ``ks`` (missing / lost masks) and the gaps before each (all lost)."""
        gap_at = gaps > 0
        lost_slots = missing & lost
        firsts = [ks[missing][:1], gap_start[gap_at][:1]]
        lost_firsts = [ks[lost_slots][:1], gap_start[gap_at][:1]]
        first = np.concatenate(firsts)
        first_lost = np.concatenate(lost_firsts)
        return cls(int(np.count_nonzero(missing) + gaps.sum()),
                   int(np.count_nonzero(lost_slots) + gaps.sum()),
                   int(first.min()) if len(first) else None,
                   int(first_lost.min()) if len(first_lost) else None)

    def then(self, later: _Missing) -> _Missing:
        return _Missing(self.missing + later.missing, self.lost + later.lost,
                        self.first_missing if self.first_missing is not None else later.first_missing,
                        self.first_lost if self.first_lost is not None else later.first_lost)


def _first_of_each(ks: np.ndarray) -> np.ndarray:
    """Indices of the first occurrence of each k, in input order."""
    if len(ks) < 2 or np.all(ks[1:] > ks[:-1]):  # increasing: every k once (the usual case)
        return np.arange(len(ks))
    _, first = np.unique(ks, return_index=True)
    return np.sort(first)


def _last_of_each(ks: np.ndarray) -> np.ndarray:
    """Indices of the last occurrence of each k, in input order."""
    if len(ks) < 2 or np.all(ks[1:] > ks[:-1]):
        return np.arange(len(ks))
    _, last_reversed = np.unique(ks[::-1], return_index=True)
    return np.sort(len(ks) - 1 - last_reversed)
