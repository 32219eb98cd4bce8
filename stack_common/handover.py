"""What crosses between the real-time loop thread and the other threads of its process,
without the loop ever waiting for one of them (no rclpy here).

ros2_control's pattern: the controller manager's loop reads set-points from a
realtime buffer and publishes for observers through a RealtimePublisher that drops
rather than waits. Here:

* :class:`ReferenceWindow`: the references the reference node publishes ahead (its
  look-ahead, 500 samples), written by the executor thread as they arrive, read by the
  loop for the sample it is answering. No lock on the loop's side: a slot is written
  (invalidate, value, index) and read (index, value, index again) so a read during a
  write sees "not there", never a torn value. The loop only waits in lockstep, which has
  no deadline (``wait_for``).
* :class:`LatestValue`: the newest of something set elsewhere (a parameter set), taken
  by the loop at its next tick.
* :class:`ObserverOutbox`: the loop's messages for observers (the recorder, live views),
  published by a thread of its own; when that thread falls ``capacity`` items behind, new
  items are dropped and counted. In lockstep (``synchronous``) the loop publishes them
  itself and, every ``ack_every`` items, waits until every reader has acknowledged them,
  so a writer's history never overwrites a sample the recorder has not received.

* :class:`CommandBeat`: the loop's commands as a beat the other threads start their
  heavier work on (the executor's reference intake and diagnostics): right after a
  command the next state is a period away, so their share of the GIL falls where the loop
  needs none of it; :func:`in_pieces` runs a longer job a piece per beat.

CPython's GIL makes each list slot and attribute store atomic; what the loop must never
do is block on a lock a non-real-time thread may hold while it is descheduled.
"""

from __future__ import annotations

import contextlib
import os
import select
import threading
import time
from collections.abc import Callable
from queue import SimpleQueue

WINDOW_SIZE = 4096  # > the reference node's look-ahead (500) and the writer history (1000)


class ReferenceWindow:
    def __init__(self, size: int = WINDOW_SIZE) -> None:
        self._size = size
        self._k = [-1] * size
        self._values: list = [None] * size
        self._waiting = False
        self._changed = threading.Condition()
        self.received = 0
        self.newest = -1

    def put(self, k: int, value) -> None:
        """Sample k's reference (the writer: one thread). ``value`` is never changed after."""
        i = k % self._size
        self._k[i] = -1
        self._values[i] = value
        self._k[i] = k
        self.received += 1
        if k > self.newest:
            self.newest = k
        if self._waiting:
            with self._changed:
                self._changed.notify_all()

    def get(self, k: int):
        """Sample k's reference, or None when it has not arrived (or was overwritten)."""
        i = k % self._size
        if self._k[i] != k:
            return None
        value = self._values[i]
        return value if self._k[i] == k else None

    def wait_for(self, k: int, timeout_s: float):
        """Sample k's reference, waiting up to ``timeout_s`` (lockstep, and a realtime loop
        before its first period, never within one); None if it did not come."""
        value = self.get(k)
        if value is not None or timeout_s <= 0:
            return value
        deadline = time.monotonic() + timeout_s
        with self._changed:
            self._waiting = True
            try:
                while (value := self.get(k)) is None:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        return None
                    self._changed.wait(remaining)
            finally:
                self._waiting = False
        return value


class LatestValue:
    """``put`` from any thread; ``take`` returns the newest value once (None: nothing new)."""

    def __init__(self) -> None:
        self._value = None

    def put(self, value) -> None:
        self._value = value

    def take(self):
        value, self._value = self._value, None  # one tuple swap: atomic under the GIL
        return value


class ObserverOutbox:
    """Observers' messages off the loop's critical path.

    ``put(fn, *args)``: ``fn(*args)`` publishes (it encodes too, so that work leaves the
    loop thread as well). ``synchronous``: call it at once in the caller's thread and, every
    ``ack_every`` calls (0: never), ``wait_for_acks()`` (lockstep). Otherwise a thread started
    by :meth:`start` calls it; ``dropped`` counts what came while ``capacity`` were waiting.

    ``put_report(fn, *args)``: the same for a report (a log line, a safety event), which a
    full outbox still takes, up to ``report_reserve`` beyond the capacity: a backlog of
    samples, the usual cause of a full outbox on a loaded machine, must not cost the log the
    line saying the safety layer latched. ``dropped_reports`` counts those beyond the reserve.
    """

    def __init__(self, *, synchronous: bool, capacity: int = 512, report_reserve: int = 64,
                 ack_every: int = 0, wait_for_acks: Callable[[], None] = lambda: None,
                 on_error=None) -> None:
        self.synchronous = synchronous
        self.capacity = capacity
        self.report_reserve = report_reserve
        self._ack_every = ack_every
        self._wait_for_acks = wait_for_acks
        self._on_error = on_error or (lambda exc: None)
        self._queue: SimpleQueue = SimpleQueue()
        self._put = 0  # counters, each written by one thread only
        self._done = 0
        self.dropped = 0
        self.dropped_reports = 0
        self.published = 0
        self.max_backlog = 0
        self.busy_s = 0.0  # time spent in fn calls (its thread's share of the GIL, roughly)
        self._thread: threading.Thread | None = None
        self._stop = object()
        self.work_log = None  # something whose run(fn, *args) calls fn (a profile stamps each item so)

    @property
    def backlog(self) -> int:
        return self._put - self._done

    def put(self, fn, *args) -> bool:
        """Publish, or hand over for publishing; False when dropped."""
        return self._hand_over(fn, args, report=False)

    def put_report(self, fn, *args) -> bool:
        """As :meth:`put`, for a report: taken up to ``report_reserve`` beyond the capacity."""
        return self._hand_over(fn, args, report=True)

    def _hand_over(self, fn, args, report: bool) -> bool:
        if self.synchronous:
            self._call(fn, args)
            if self._ack_every and self.published % self._ack_every == 0:
                self._wait_for_acks()
            return True
        backlog = self._put - self._done
        if report and backlog >= self.capacity + self.report_reserve:
            self.dropped_reports += 1
            return False
        if not report and backlog >= self.capacity:
            self.dropped += 1
            return False
        if backlog + 1 > self.max_backlog:
            self.max_backlog = backlog + 1
        self._put += 1
        self._queue.put((fn, args))
        return True

    def _call(self, fn, args) -> None:
        t0 = time.perf_counter()
        try:
            if self.work_log is None:
                fn(*args)
            else:
                self.work_log.run(fn, *args)
        except Exception as exc:  # noqa: BLE001 - an observer's failure must not stop the loop
            self._on_error(exc)
        self.busy_s += time.perf_counter() - t0
        self.published += 1

    def start(self, name: str = "observers", on_start: Callable[[], None] | None = None,
              beat: CommandBeat | NoBeat | None = None) -> None:
        """The observers' thread; ``beat``: each item waits until it is clear of the loop's
        next state (:meth:`CommandBeat.clear_for_work`)."""
        if self.synchronous or self._thread is not None:
            return
        clear = (beat or NO_BEAT).clear_for_work

        def run() -> None:
            if on_start is not None:
                on_start()
            while (item := self._queue.get()) is not self._stop:
                clear()
                self._call(*item)
                self._done += 1

        self._thread = threading.Thread(target=run, name=name, daemon=True)
        self._thread.start()

    def close(self, timeout_s: float = 5.0) -> bool:
        """Publish what is waiting, then stop the thread; True when everything went out."""
        if self._thread is None:
            self._wait_for_acks()
            return True
        self._queue.put(self._stop)
        self._thread.join(timeout_s)
        alive = self._thread.is_alive()
        self._thread = None
        return not alive and self.backlog == 0


class CommandBeat:
    """The loop's commands as a beat: ``beat()`` on the loop's thread after each command;
    ``after_next(fn)`` on another thread runs ``fn()`` right after the next one.

    A thread holding the GIL when a plant state arrives makes the loop wait for it (up to
    ``sys.getswitchinterval()`` at a time): timed in one composed bridge run, nine in ten of
    the states the loop turned to more than 100 µs late had arrived during the executor's
    5 ms reference intake, whose beat had no relation to the rig's. Started on the beat,
    such work runs where the next state is a period away.

    The wait is bounded: ``after_next`` runs ``fn`` at once when the loop has not beaten
    for ``idle_periods`` periods (it is not running yet, or it stalls: nothing to keep out
    of the way of), and after ``wait_periods`` at most. The loop never waits: it wakes a
    waiter through an eventfd (a write that cannot block), and only when one waits.
    """

    def __init__(self, period_s: float, *, wait_periods: float = 2.0, idle_periods: float = 3.0,
                 guard_periods: float = 0.3, clock=time.monotonic) -> None:
        self.period_s = period_s
        self.guard_s = guard_periods * period_s
        self.wait_s = wait_periods * period_s
        self.idle_s = idle_periods * period_s
        self._clock = clock
        self.beats = 0
        self.last_beat_s = -float("inf")
        self._waiting = 0
        self._waiters = threading.Lock()
        self._fd = os.eventfd(0, os.EFD_NONBLOCK | os.EFD_CLOEXEC)
        self.waited = 0  # calls that waited for a beat, and of those, the ones that timed out
        self.timed_out = 0

    def beat(self) -> None:
        """The loop's thread, after a command."""
        self.beats += 1
        self.last_beat_s = self._clock()
        if self._waiting:
            os.eventfd_write(self._fd, 1)

    def clear_for_work(self) -> None:
        """Before a short piece of work on another thread (an observer's message): at once
        early in a period, but when the next state is due within ``guard_periods`` (or
        less: the beat comes after the command, a little after that period's state), wait
        for the next beat instead."""
        since = self._clock() - self.last_beat_s
        if self.period_s - self.guard_s <= since <= self.idle_s:
            self._wait()

    def after_next(self, fn, *args):
        """``fn(*args)`` right after the loop's next command (see the class); its result."""
        if self._clock() - self.last_beat_s <= self.idle_s:
            self._wait()
        return fn(*args)

    def _wait(self) -> None:
        # The waiters (the executor's thread, the observers') share a lock the loop never takes.
        start = self.beats
        with self._waiters:
            self.waited += 1
            self._waiting += 1  # before the check: a beat after it writes the eventfd
        try:
            if self.beats == start:
                select.select((self._fd,), (), (), self.wait_s)
        finally:
            with self._waiters:
                self._waiting -= 1
                self._drain()
                if self.beats == start:
                    self.timed_out += 1

    def _drain(self) -> None:
        with contextlib.suppress(BlockingIOError):
            os.eventfd_read(self._fd)

    def __del__(self) -> None:
        fd = getattr(self, "_fd", None)
        if fd is not None:
            self._close(fd)

    _close = staticmethod(os.close)  # held here: at the interpreter's exit os may be gone


class NoBeat:
    """A node with no loop beside it (standalone, or lockstep): its work runs at once."""

    waited = 0
    timed_out = 0

    def beat(self) -> None:
        pass

    def clear_for_work(self) -> None:
        pass

    @staticmethod
    def after_next(fn, *args):
        return fn(*args)


NO_BEAT = NoBeat()


_DONE = object()


def in_pieces(beat, work) -> None:
    """Run ``work``, a generator that yields between its pieces, each piece right after a
    beat of its own (``beat.after_next``): a job longer than a period's quiet part (a
    diagnostics report: its values, then its message) kept clear of the loop's states as a
    short one is. With :data:`NO_BEAT`, all of it at once."""
    pieces = iter(work)
    while beat.after_next(next, pieces, _DONE) is not _DONE:
        pass
