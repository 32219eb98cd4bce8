"""What every node reports on /diagnostics: counters, rates, latency percentiles.

Plain Python (no rclpy) except :func:`diagnostic_array`, which builds the message.
"""

from __future__ import annotations

import threading
import time
from array import array
from collections import Counter

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

OK = DiagnosticStatus.OK
WARN = DiagnosticStatus.WARN
ERROR = DiagnosticStatus.ERROR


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

    Thread-safe: a realtime loop adds while the report timer reads.
    """

    def __init__(self) -> None:
        self._samples = array("d")
        self._lock = threading.Lock()

    def add(self, seconds: float) -> None:
        with self._lock:
            self._samples.append(seconds)

    def __len__(self) -> int:
        return len(self._samples)

    def percentiles_us(self) -> dict[str, float]:
        with self._lock:
            arr = np.array(self._samples, dtype=np.float64) * 1e6
        if arr.size == 0:
            return {"p50_us": float("nan"), "p99_us": float("nan"), "max_us": float("nan")}
        p50, p99 = np.percentile(arr, [50.0, 99.0])
        return {"p50_us": float(p50), "p99_us": float(p99), "max_us": float(arr.max())}

    def values(self, prefix: str) -> dict[str, str]:
        return {f"{prefix}_{key}": f"{value:.1f}" for key, value in self.percentiles_us().items()}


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


def diagnostic_array(stamp, name: str, level: int, message: str, values: dict) -> DiagnosticArray:
    """One DiagnosticStatus named after the node; values become KeyValue pairs."""
    status = DiagnosticStatus(level=level, name=name, message=message, hardware_id="")
    status.values = [KeyValue(key=str(k), value=str(v)) for k, v in values.items()]
    msg = DiagnosticArray(status=[status])
    msg.header.stamp = stamp
    return msg


def values_from_status(status: DiagnosticStatus) -> dict[str, str]:
    return {kv.key: kv.value for kv in status.values}
