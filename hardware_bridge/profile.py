"""Where a rig period's time goes in the composed bridge: each answered sample's path from
the rig's state datagram reaching this host to the command answering it leaving, stage by
stage (``python -m control_loop --plant hardware --profile FILE.npz``).

Per sample k, on CLOCK_MONOTONIC (the rig's round trip is on its own), ns:

* ``arrived``: the state datagram queued on the bridge's socket (the kernel's receive
  stamp: :meth:`hardware_bridge.held_io.HeldGilSocket.last_arrival_ns`);
* ``woke``: the UDP thread back from ``select()`` with the GIL (Python runs again), or,
  for a datagram read in the same wake as another, done with that one (or its arrival, if
  it came after: the thread, already awake, turns to it as it queues);
* ``received``: ``recvfrom`` returned it (:mod:`hardware_bridge.held_io`);
* ``checked``: the rig link accepted it (HMAC, session, sequence);
* ``answered``: the controller's answer to it;
* ``sent``: the command through the safety layer and ``sendto`` (on its way to the rig,
  which may have it before this stamp if the thread is preempted right after the call);
* ``handed_over``: the sample and the answer in the observers' outbox;

and ``round_trip``: the rig's own figure for that command (its state sent → the command
received, on the rig's clock, reported in a later state), so the rig's side of the round
trip (its send, the wire both ways, its wake-up and receive) is at most ``round_trip −
(answered − arrived)`` and about ``round_trip − (sent − arrived)``.

Beside them, the start and end of each piece of work of the process's other Python threads
(``WORKERS``: the executor's timed work, the observers' items), which hold the GIL in turns
with the loop: a state that arrives during one waits for it. The table says, of the states
the loop turned to more than ``LATE_WAKE_NS`` after their arrival, how many arrived during
each, and a second table how long each kind of piece took (named after its function),
from its start to its end and in CPU time (its thread's: without its waits for the GIL),
then of the pieces more than ``LONG_OFF_CPU_NS`` off the CPU, what took them off
(:func:`off_cpu_causes`, from each piece's context switches).

    python -m hardware_bridge.profile FILE.npz [--timed-only]   # each stage's p50 / p99 / max
    python -m hardware_bridge.profile FILE.npz --windows 6       # and the same stages over the run
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

import numpy as np

from stack_common.cli_args import positive_float

POINTS = ("arrived", "woke", "received", "checked", "answered", "sent", "handed_over")
ARRIVED, WOKE, RECEIVED, CHECKED, ANSWERED, SENT, HANDED_OVER = range(len(POINTS))
UNSET = -1
# The other threads whose work the profile stamps, and what a piece of it is.
WORKERS = {"executor": "the executor's timed work", "observers": "an observer's item"}
LATE_WAKE_NS = 100_000  # a state turned to later than this after its arrival
LONG_OFF_CPU_NS = 1_000_000  # a piece of work off its CPU this long: what took it off (off_cpu_causes)


def thread_switches() -> tuple[int, int]:
    """The calling thread's context switches so far: (voluntary, involuntary). A voluntary
    one is a wait (for the GIL, a lock, a system call); an involuntary one, the kernel
    giving its CPU to another thread."""
    usage = resource.getrusage(resource.RUSAGE_THREAD)
    return usage.ru_nvcsw, usage.ru_nivcsw


def work_name(fn, args) -> str:
    """What a piece of work is: its function's name, or for a piece of a job run in pieces
    (``next`` on the job's generator, :func:`stack_common.handover.in_pieces`), the job's."""
    target = args[0] if fn is next and args else fn
    return getattr(target, "__qualname__", type(target).__name__)


class WorkLog:
    """Start and end (ns) of each piece of one thread's work, the thread's CPU time in it
    (what it ran, without its waits for the GIL or the CPU), its context switches in it
    (voluntary, involuntary: :func:`thread_switches`), and what it was (an index into
    ``names``), the first ``capacity`` of them (one thread writes it)."""

    def __init__(self, capacity: int, clock_ns=time.monotonic_ns, cpu_ns=time.thread_time_ns,
                 switches=thread_switches) -> None:
        self.spans = np.full((capacity, 2), UNSET, dtype=np.int64)
        self.cpu = np.full(capacity, UNSET, dtype=np.int64)
        self.switches = np.full((capacity, 2), UNSET, dtype=np.int64)
        self._cpu_ns = cpu_ns
        self._switches = switches
        self.kinds = np.full(capacity, UNSET, dtype=np.int16)
        self._index: dict[str, int] = {}  # name -> kind, in the order first seen
        self.count = 0
        self._clock_ns = clock_ns

    def run(self, fn, *args):
        """``fn(*args)``, stamped; its result."""
        switched = self._switches()
        start, cpu = self._clock_ns(), self._cpu_ns()
        try:
            return fn(*args)
        finally:
            if self.count < len(self.spans):
                self.cpu[self.count] = self._cpu_ns() - cpu
                self.switches[self.count] = np.subtract(self._switches(), switched)
                self.spans[self.count] = (start, self._clock_ns())
                name = work_name(fn, args)
                self.kinds[self.count] = self._index.setdefault(name, len(self._index))
                self.count += 1

    @property
    def names(self) -> list[str]:
        """What each kind is (``kinds`` index it)."""
        return list(self._index)

    def kept(self) -> np.ndarray:
        return self.spans[:self.count]

    def arrays(self, prefix: str) -> dict[str, np.ndarray]:
        """What :meth:`RigLoopProfile.save` keeps of it."""
        return {prefix: self.kept(), f"{prefix}_kind": self.kinds[:self.count],
                f"{prefix}_cpu": self.cpu[:self.count], f"{prefix}_switches": self.switches[:self.count],
                f"{prefix}_names": np.array(self.names, dtype=str)}


class StampedBeat:
    """A command beat (:class:`stack_common.handover.CommandBeat`, or none) whose work is
    stamped in ``log`` once its wait is over."""

    def __init__(self, beat, log: WorkLog) -> None:
        self._beat = beat
        self._log = log

    def after_next(self, fn, *args):
        return self._beat.after_next(self._log.run, fn, *args)


class RigLoopProfile:
    """The stage stamps of samples 0..n−1 (a row per sample, kept once it is answered)."""

    def __init__(self, n_samples: int, clock_ns=time.monotonic_ns) -> None:
        self.rows = np.full((n_samples, len(POINTS)), UNSET, dtype=np.int64)
        self.round_trip_ns = np.full(n_samples, UNSET, dtype=np.int64)
        self._clock_ns = clock_ns
        self._pending = [UNSET] * len(POINTS)
        # The executor's timed work: a reference intake every 5 samples, diagnostics twice a
        # second; the observers: two items a sample. Room for all of them, and more.
        self.work = {"executor": WorkLog(n_samples, clock_ns), "observers": WorkLog(3 * n_samples, clock_ns)}

    def datagram(self, arrived_ns: int, woke_ns: int) -> None:
        """A datagram read: its stages start over (a datagram that is no answered state is dropped)."""
        pending = self._pending
        pending[:] = (UNSET,) * len(POINTS)
        pending[ARRIVED], pending[RECEIVED] = arrived_ns, self._clock_ns()
        pending[WOKE] = max(woke_ns, arrived_ns)  # a thread already awake turns to it as it queues

    def mark(self, point: int) -> None:
        self._pending[point] = self._clock_ns()

    def answered(self, k: int) -> None:
        """Sample k's answer handed over: its row is kept (the first time only: sample 0 is
        asked again until the controller answers it)."""
        self.mark(HANDED_OVER)
        if 0 <= k < len(self.rows) and self.rows[k, SENT] == UNSET:
            self.rows[k] = self._pending

    def rig_round_trip(self, k: int | None, latency_ns: int) -> None:
        if k is not None and 0 <= k < len(self.round_trip_ns):
            self.round_trip_ns[k] = latency_ns

    def save(self, path: Path) -> None:
        work = {}
        for name, log in self.work.items():
            work.update(log.arrays(f"work_{name}"))
        np.savez(path, points=np.array(POINTS), rows=self.rows, round_trip_ns=self.round_trip_ns, **work)


# --- the table ----------------------------------------------------------------------------------

STAGES = (  # (name, from, to): each a step of the critical path
    ("datagram queued → thread turns to it (wake-up, GIL, queue)", ARRIVED, WOKE),
    ("recvfrom", WOKE, RECEIVED),
    ("rig link check", RECEIVED, CHECKED),
    ("controller's answer", CHECKED, ANSWERED),
    ("safety layer, sendto", ANSWERED, SENT),
    ("bridge: datagram in → command out", ARRIVED, SENT),
    ("observers' hand-over (after the command)", SENT, HANDED_OVER),
)


def stage_table(rows: np.ndarray, round_trip_ns: np.ndarray,
                timed_only: bool = False) -> list[tuple[str, int, float, float, float]]:
    """(stage, samples, p50, p99, max) in µs, over the samples with every stamp (sample 0,
    the hand-shake, left out; ``timed_only``: and a round trip the rig timed, i.e. while
    the leg was under control, not held after a latch), then the rig's round trip and its
    part outside the bridge."""
    complete = np.all(rows != UNSET, axis=1)
    if timed_only:
        complete &= round_trip_ns != UNSET
    complete[:1] = False
    table = []

    def add(name: str, values) -> None:
        values = np.asarray(values, dtype=float) / 1e3
        if values.size:
            table.append((name, int(values.size), float(np.percentile(values, 50)),
                          float(np.percentile(values, 99)), float(values.max())))
        else:
            table.append((name, 0, float("nan"), float("nan"), float("nan")))

    for name, start, end in STAGES:
        add(name, rows[complete, end] - rows[complete, start])
    paired = complete & (round_trip_ns != UNSET)
    add("rig: state sent → command received (round trip)", round_trip_ns[paired])
    add("rig's side: round trip − bridge in → out",
        round_trip_ns[paired] - (rows[paired, SENT] - rows[paired, ARRIVED]))
    return table


WINDOW_STAGES = STAGES[1:5]  # the loop's own work: no wait in them, only what it runs


def window_table(rows: np.ndarray, round_trip_ns: np.ndarray, window_s: float,
                 timed_only: bool = False, late_ns: int = LATE_WAKE_NS) -> list[tuple]:
    """The run in windows of ``window_s`` seconds of the states' arrival (from the first's):
    (start s, samples, % turned to more than ``late_ns`` after arrival, the p50 of each of
    the loop's own stages (:data:`WINDOW_STAGES`), the round trip's p50 and p99; µs) per
    window with samples, over the samples :func:`stage_table` takes. Work that costs more
    in one stretch of the run than in another, with the code the same, is the machine's
    speed changing under it (or a neighbour's load on the same cores)."""
    complete = np.all(rows != UNSET, axis=1)
    if timed_only:
        complete &= round_trip_ns != UNSET
    complete[:1] = False
    if not complete.any():
        return []
    arrived = rows[complete, ARRIVED]
    window = ((arrived - arrived.min()) // int(window_s * 1e9)).astype(np.int64)
    kept, trips = rows[complete], round_trip_ns[complete]
    table = []
    for w in np.unique(window):
        mine = window == w
        part = kept[mine]
        late = 100.0 * float(np.mean((part[:, WOKE] - part[:, ARRIVED]) > late_ns))
        stages = [float(np.percentile(part[:, end] - part[:, start], 50)) / 1e3
                  for _, start, end in WINDOW_STAGES]
        timed = trips[mine]
        timed = timed[timed != UNSET] / 1e3
        trip = (float(np.percentile(timed, 50)), float(np.percentile(timed, 99))) if timed.size \
            else (float("nan"), float("nan"))
        table.append((float(w * window_s), int(mine.sum()), late, *stages, *trip))
    return table


def late_wakes(rows: np.ndarray, work: dict[str, np.ndarray], late_ns: int = LATE_WAKE_NS) -> dict:
    """Of the samples with every stamp (sample 0 left out), those turned to more than
    ``late_ns`` after their arrival, and how many of those arrived during a piece of each
    worker's work (``work``: name → (start, end) rows in time order), or during none."""
    complete = np.all(rows != UNSET, axis=1)
    complete[:1] = False
    arrived = rows[complete, ARRIVED]
    late = arrived[(rows[complete, WOKE] - arrived) > late_ns]
    during, none = {}, np.ones(len(late), dtype=bool)
    for name, spans in work.items():
        j = np.searchsorted(spans[:, 0], late, side="right") - 1  # the last piece started before
        inside = (j >= 0) & (spans[np.maximum(j, 0), 1] > late) if len(spans) else np.zeros(len(late), bool)
        during[name] = int(inside.sum())
        none &= ~inside
    return {"samples": int(complete.sum()), "late": int(len(late)), "during": during, "none": int(none.sum())}


def work_table(spans: np.ndarray, kinds: np.ndarray, cpu: np.ndarray, names) -> list[tuple]:
    """(what, pieces, p50, p99, max of start → end, p50, p99 of the CPU time; µs) of each
    kind of one thread's work."""
    table = []
    for i, name in enumerate(names):
        mine = kinds == i
        us = (spans[mine, 1] - spans[mine, 0]) / 1e3
        if len(us):
            table.append((str(name), len(us), *np.percentile(us, [50, 99]), float(us.max()),
                          *np.percentile(cpu[mine] / 1e3, [50, 99])))
    return table


def off_cpu_causes(spans: np.ndarray, cpu: np.ndarray, switches: np.ndarray,
                   min_off_ns: int = LONG_OFF_CPU_NS) -> dict[str, int]:
    """Of one thread's pieces of work that spent more than ``min_off_ns`` off its CPU (start
    → end minus its CPU time), how many the kernel took the CPU from (``preempted``: an
    involuntary switch), how many waited of their own accord and were not preempted
    (``waited``: the GIL, a lock, a system call), and how many neither (``unswitched``:
    off the CPU without the kernel switching the thread out, i.e. its virtual CPU itself
    stopped by the host, or time spent in interrupts)."""
    off = (spans[:, 1] - spans[:, 0]) - cpu > min_off_ns
    voluntary, involuntary = switches[off, 0], switches[off, 1]
    return {"pieces": int(off.sum()), "preempted": int((involuntary > 0).sum()),
            "waited": int(((voluntary > 0) & (involuntary == 0)).sum()),
            "unswitched": int(((voluntary == 0) & (involuntary == 0)).sum())}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hardware_bridge.profile",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("profile", type=Path, help="the .npz control_loop --plant hardware --profile wrote")
    parser.add_argument("--timed-only", action="store_true",
                        help="only the samples whose command the rig timed (the leg under control)")
    parser.add_argument("--windows", type=positive_float, metavar="S",
                        help="then the run in windows of S seconds: each of the loop's own stages "
                             "(p50) and the round trip (p50, p99) per window")
    args = parser.parse_args(argv)
    try:
        with np.load(args.profile) as data:
            if tuple(data["points"]) != POINTS:
                raise ValueError(f"its points are {list(data['points'])}, expected {list(POINTS)}")
            rows, round_trip_ns = data["rows"], data["round_trip_ns"]
            work = {name: data[f"work_{name}"] for name in WORKERS if f"work_{name}" in data}
            kinds = {name: (data[f"work_{name}_kind"], data[f"work_{name}_cpu"], data[f"work_{name}_names"])
                     for name in work if f"work_{name}_kind" in data}
            switches = {name: data[f"work_{name}_switches"] for name in kinds
                        if f"work_{name}_switches" in data}
    except (OSError, KeyError, ValueError) as exc:
        print(f"error: {args.profile}: not a rig loop profile ({exc})", file=sys.stderr)
        return 2
    print(f"{'stage':<52} {'samples':>8} {'p50 µs':>8} {'p99 µs':>8} {'max µs':>9}")
    for name, n, p50, p99, peak in stage_table(rows, round_trip_ns, args.timed_only):
        print(f"{name:<52} {n:>8} {p50:>8.1f} {p99:>8.1f} {peak:>9.1f}")
    if work:
        w = late_wakes(rows, work)
        late = max(w["late"], 1)
        percent = {name: 100 * n / late for name, n in (*w["during"].items(), ("none", w["none"]))}
        share = ", ".join(f"{WORKERS[name]} {percent[name]:.1f} %" for name in w["during"])
        print(f"states turned to more than {LATE_WAKE_NS / 1e3:g} µs after their arrival: {w['late']} of "
              f"{w['samples']}; arrived during {share}; during none {percent['none']:.1f} %")
    for worker, (kind, cpu, names) in kinds.items():
        title = f"{WORKERS[worker]}: start → end; CPU"
        print(f"\n{title:<52} {'pieces':>8} {'p50 µs':>8} {'p99 µs':>8} {'max µs':>9} {'CPU p50':>8} "
              f"{'CPU p99':>8}")
        for name, n, p50, p99, peak, cpu50, cpu99 in work_table(work[worker], kind, cpu, names):
            print(f"  {name:<50} {n:>8} {p50:>8.1f} {p99:>8.1f} {peak:>9.1f} {cpu50:>8.1f} {cpu99:>8.1f}")
        if worker in switches:
            c = off_cpu_causes(work[worker], cpu, switches[worker])
            print(f"  off the CPU > {LONG_OFF_CPU_NS / 1e6:g} ms: {c['pieces']} pieces; preempted "
                  f"{c['preempted']}, waited (not preempted) {c['waited']}, neither {c['unswitched']}")
    if args.windows:
        print_windows(window_table(rows, round_trip_ns, args.windows, args.timed_only), args.windows)
    return 0


def print_windows(table: list[tuple], window_s: float) -> None:
    short = ("recvfrom", "check", "answer", "sendto")
    print(f"\nper {window_s:g} s of the run: % of states turned to > {LATE_WAKE_NS / 1e3:g} µs late, the "
          "loop's own stages p50 (µs), the round trip p50 / p99 (µs)")
    print(f"{'from s':>7} {'samples':>8} {'late %':>7} " + " ".join(f"{n:>8}" for n in short)
          + f" {'trip p50':>8} {'trip p99':>8}")
    for start, n, late, *values in table:
        print(f"{start:>7.1f} {n:>8} {late:>7.1f} " + " ".join(f"{v:>8.1f}" for v in values))


if __name__ == "__main__":
    sys.exit(main())
