"""What every node reports on /diagnostics: counters, rates, latency percentiles.

Plain Python (no rclpy): :func:`diagnostic_cdr` writes the message's bytes, which a node
publishes as they are.
"""

from __future__ import annotations

import math
import threading
import time
from array import array
from collections import Counter
from typing import TYPE_CHECKING

import numpy as np

from stack_contract.cdr import diagnostic_array_writer

if TYPE_CHECKING:
    from diagnostic_msgs.msg import DiagnosticStatus

# diagnostic_msgs/DiagnosticStatus's levels
OK = 0
WARN = 1
ERROR = 2


class RejectCounter:
    """Rejected messages counted by reason, with a throttled log line per reason."""

    def __init__(self, log, throttle_s: float = 1.0) -> None:
        self.counts: Counter[str] = Counter()
        self._log = log
        self._throttle_s = throttle_s
        self._last_log: dict[str, float] = {}

    def reject(self, reason: str, detail: str) -> None:
        self.counts[reason] += 1
        now = time.monotonic()
        if now - self._last_log.get(reason, -1e9) >= self._throttle_s:
            self._last_log[reason] = now
            self._log(f"rejected ({reason}, {self.counts[reason]} so far): {detail}")

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def values(self, prefix: str = "rejected") -> dict[str, str]:
        out = {f"{prefix}_total": str(self.total)}
        out.update({f"{prefix}.{reason}": str(n) for reason, n in sorted(self.counts.items())})
        return out


class LatencyStats:
    """Latencies (s) of a whole run; percentiles in µs for the reports.

    A histogram, so adding is O(1) and a report costs the same however long the run:
    bins of 1 µs up to 5 ms, 10 µs up to 50 ms, 1 ms up to 10 s (one overflow bin above);
    a percentile is its bin's midpoint, the maximum is exact. (Percentiles over every
    sample of the run took 1-3 ms per 2 Hz report after a minute: a stall of the 1 kHz
    loop twice a second.) Thread-safe: a realtime loop adds while the report timer reads;
    the reader takes no lock (its copy of the bins is one C call under the GIL), so the
    loop never waits for a report being built.
    """

    # (upper edge µs, bin width µs) of each range; the first bin of a range starts at
    # the previous range's upper edge.
    _RANGES = ((5_000, 1), (50_000, 10), (10_000_000, 1_000))

    def __init__(self) -> None:
        lower, edges, self._bins = 0, [], []  # _bins: (upper, lower, width, first bin) per range
        for upper, width in self._RANGES:
            self._bins.append((upper, lower, width, sum(e.size for e in edges)))
            edges.append(np.arange(lower, upper, width, dtype=np.float64))
            lower = upper
        self._overflow_bin = sum(e.size for e in edges)
        self._lower_us = np.concatenate([*edges, [float(lower)]])  # the last bin: overflow
        self._width_us = np.diff(np.append(self._lower_us, lower + self._RANGES[-1][1]))
        self._counts = array("q", bytes(8 * self._lower_us.size))
        self._n = 0
        self._max_us = float("-inf")
        self._lock = threading.Lock()

    def _bin(self, us: float) -> int:
        for upper, lower, width, first in self._bins:
            if us < upper:
                return first + int((us - lower) // width) if us > lower else first
        return self._overflow_bin

    def add(self, seconds: float) -> None:
        us = seconds * 1e6
        i = self._bin(us)
        with self._lock:
            self._counts[i] += 1
            self._n += 1
            if us > self._max_us:
                self._max_us = us

    def __len__(self) -> int:
        return self._n

    def percentiles_us(self) -> dict[str, float]:
        # The cumulative counts straight from the loop's bins (no copy): its last element is
        # the n it is consistent with. Integer targets: a float one made searchsorted convert
        # all ~19 500 bins to float, twice per report (cumulative ≥ x ⟺ cumulative ≥ ⌈x⌉).
        cumulative = np.cumsum(np.frombuffer(self._counts, dtype=np.int64))
        n, max_us = int(cumulative[-1]), self._max_us
        if n == 0:
            return {"p50_us": float("nan"), "p99_us": float("nan"), "max_us": float("nan")}
        cap = max_us if max_us > float("-inf") else float("inf")  # read between a bin and the maximum
        out = {}
        for name, q in (("p50_us", 0.50), ("p99_us", 0.99)):
            i = int(np.searchsorted(cumulative, math.ceil(q * n)))  # the bin holding the q-th sample
            out[name] = float(min(self._lower_us[i] + self._width_us[i] / 2, cap))
        out["max_us"] = float(max_us) if max_us > float("-inf") else out["p99_us"]
        return out

    def values(self, prefix: str, percentiles: dict[str, float] | None = None) -> dict[str, str]:
        """The report's strings; ``percentiles``: :meth:`percentiles_us` already taken."""
        percentiles = self.percentiles_us() if percentiles is None else percentiles
        return {f"{prefix}_{key}": f"{percentiles[key]:.1f}" for key in ("p50_us", "p99_us", "max_us")}


class SentStates:
    """When each sample's state was published, for pairing it with its answer on a plant
    whose commands carry no stamp (realtime sim, bridge): /controller/state names the
    sample a command answered. Answers come in order, so an answer to k retires every
    older sample too; ``cap`` bounds the store while nothing answers (a dead controller)."""

    def __init__(self, cap: int = 4096) -> None:
        self._sent: dict[int, float] = {}
        self._cap = cap

    def published(self, k: int, when: float) -> None:
        self._sent[k] = when
        if len(self._sent) > self._cap:
            for old in list(self._sent)[:self._cap // 2]:
                del self._sent[old]

    def answered(self, k: int, command_arrived: float) -> float | None:
        """State k published → the command answering it arrived (s); None when k's state is
        not known here or the newest command is older than it."""
        sent = self._sent.pop(k, None)
        while self._sent and (oldest := next(iter(self._sent))) < k:
            del self._sent[oldest]
        if sent is None or command_arrived < sent:
            return None
        return command_arrived - sent


class RateMeter:
    """Events per second over the interval since the last ``rate()`` call."""

    def __init__(self) -> None:
        self.count = 0
        self._last_count = 0
        self._last_time = time.monotonic()

    def tick(self) -> None:
        self.count += 1

    def rate(self) -> float:
        now = time.monotonic()
        dt = now - self._last_time
        hz = (self.count - self._last_count) / dt if dt > 0 else 0.0
        self._last_count, self._last_time = self.count, now
        return hz


def diagnostic_cdr(stamp_ns: int, name: str, level: int, message: str, values: dict) -> bytes:
    """A DiagnosticArray of one DiagnosticStatus named after the node, serialized; values
    become KeyValue pairs (strings). Bytes, not an rclpy message: building one and its
    conversion when published took ~0.23 ms a report of 80 values (the composed loop's
    executor thread, beside the loop), the bytes ~0.085 ms (``benchmarks/bench_diagnostics.py``)."""
    status = (level, name, message, "", [(str(k), str(v)) for k, v in values.items()])
    return diagnostic_array_writer(stamp_ns, [status], record_padding=False).bytes()


def values_from_status(status: DiagnosticStatus) -> dict[str, str]:
    return {kv.key: kv.value for kv in status.values}
