"""What a period's work costs when it runs once a period: the same work back to back, and
after a gap as a 1 kHz loop leaves one (sleeping, or spinning on the clock).

    .venv/bin/python benchmarks/bench_gap.py [--repeats 3000] [--rt-priority 50]
                                             [--cpu-latency US|off] [--json]

The work is three pieces of a rig period: a datagram out and in on loopback UDP (the link's
``sendto`` and ``recvfrom``), one step of the control law
(``AdaptiveImpedanceController.step``) and a small pure-Python loop (300 additions: the
bookkeeping around them). Each is timed alone, in that order, ``--repeats`` times for each
gap. Back to back they run with warm caches; what they cost after the gap is what they cost
in a loop that does them once a millisecond, which is what the stage profiles of the
composed bridge see (docs/hardware.md, *Where a rig period's time goes*).
"""

from __future__ import annotations

import json
import socket
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from prosthesis_core.controller import AdaptiveImpedanceController, ControllerConfig  # noqa: E402
from stack_common import cpu_latency  # noqa: E402
from stack_common.cli_args import CommandLine, int_in, off_or  # noqa: E402
from stack_common.rt_thread import fifo_refusal  # noqa: E402

# (name, gap µs, spin): 0 is back to back; spin waits on the clock instead of sleeping.
GAPS = (("back to back", 0, False), ("50 µs sleep", 50, False), ("200 µs sleep", 200, False),
        ("500 µs sleep", 500, False), ("1 ms sleep", 1000, False), ("1 ms spin", 1000, True))
PIECES = ("udp out and in", "control law step", "python loop")
DATAGRAM = bytes(120)  # about a state packet's size
MAX_REPEATS = 10_000_000


class Work:
    """The three pieces, each timed (s) on ``time.perf_counter``."""

    def __init__(self) -> None:
        self.rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.rx.bind(("127.0.0.1", 0))
        self.rx.setblocking(False)
        self.tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.tx.bind(("127.0.0.1", 0))
        self.tx.setblocking(False)
        self.peer = self.rx.getsockname()
        self.controller = AdaptiveImpedanceController(ControllerConfig())
        self.zeros = np.zeros(3)
        self.grf = np.zeros(2)

    def close(self) -> None:
        self.rx.close()
        self.tx.close()

    def run(self) -> tuple[float, float, float]:
        clock = time.perf_counter
        z = self.zeros
        t0 = clock()
        self.tx.sendto(DATAGRAM, self.peer)
        self.rx.recv(2048)
        t1 = clock()
        self.controller.step(z, z, self.grf, z, z, z)
        t2 = clock()
        sum(range(300))
        t3 = clock()
        return t1 - t0, t2 - t1, t3 - t2


def wait(gap_us: int, spin: bool) -> None:
    if gap_us == 0:
        return
    if spin:
        end = time.perf_counter() + gap_us * 1e-6
        while time.perf_counter() < end:
            pass
    else:
        time.sleep(gap_us * 1e-6)


def measure(repeats: int) -> list[dict]:
    work = Work()
    try:
        for _ in range(100):  # the first calls load the JIT's code
            work.run()
        rows = []
        for name, gap_us, spin in GAPS:
            times = np.empty((repeats, len(PIECES)))
            for i in range(repeats):
                wait(gap_us, spin)
                times[i] = work.run()
            total = times.sum(axis=1)
            row = {piece: percentiles(times[:, j]) for j, piece in enumerate(PIECES)}
            rows.append({"gap": name, **row, "all three": percentiles(total)})
        return rows
    finally:
        work.close()


def percentiles(seconds: np.ndarray) -> dict:
    p50, p99 = np.percentile(seconds, (50, 99)) * 1e6
    return {"p50_us": float(p50), "p99_us": float(p99)}


def table(rows: list[dict]) -> str:
    columns = (*PIECES, "all three")
    lines = ["| gap before the work | " + " | ".join(f"{c} p50 / p99 µs" for c in columns) + " |",
             "|---|" + "---|" * len(columns)]
    for row in rows:
        cells = [f"{row[c]['p50_us']:.1f} / {row[c]['p99_us']:.1f}" for c in columns]
        lines.append(f"| {row['gap']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> int:
    parser = CommandLine(prog="bench_gap.py", description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int_in(10, MAX_REPEATS), default=3000,
                        help="timed runs per gap (default 3000)")
    parser.add_argument("--rt-priority", type=int_in(0, 99), default=0,
                        help="SCHED_FIFO priority (0: normal)")
    parser.add_argument("--cpu-latency", type=off_or(int_in(0, cpu_latency.MAX_US)), default=None,
                        help="hold /dev/cpu_dma_latency at this many us during the runs (default off)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    if args.rt_priority and (refusal := fifo_refusal(args.rt_priority)) is not None:
        print(f"bench_gap: {refusal}; normal priority", file=sys.stderr)
    rows = cpu_latency.held_or_exit(args.cpu_latency, lambda: measure(args.repeats), "bench_gap")
    print(json.dumps(rows) if args.json else table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
