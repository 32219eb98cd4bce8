"""The machine's own floor for a 1 kHz loop: a bare timer loop and nothing else.

    .venv/bin/python benchmarks/timer_floor.py [--duration 60] [--rt-priority 50]
                                               [--cpu-latency US|off] [--json]

The loop is the stack's one fixed-rate loop (``stack_common.fixed_rate.FixedRateLoop``,
the sim's realtime loop and the composed real-time loop) with nothing in it: sleep to
the next 1 ms deadline, count a missed period when a tick starts a period or more late,
catch up without skipping ticks (``--cpu-latency``: with /dev/cpu_dma_latency held, as
launch.sh --cpu-latency holds it). What this misses, any 1 kHz process on the machine misses;
bench_ros and bench_bridge run it beside their realtime runs, at the same priority.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from stack_common import cpu_latency  # noqa: E402
from stack_common.cli_args import CommandLine, int_in, off_or, positive_float  # noqa: E402
from stack_common.fixed_rate import CATCH_UP, FixedRateLoop  # noqa: E402
from stack_common.rt_thread import fifo_refusal  # noqa: E402

RATE_HZ = 1000.0


def machine_cpu_s(stat_text: str | None = None) -> dict[str, float]:
    """The machine's CPU time since boot from /proc/stat's first line, s, over all vCPUs:
    ``busy`` (user, nice, system, irq, softirq), ``idle`` (idle, iowait) and ``steal`` (time
    a vCPU that wanted to run waited for the hypervisor). Steal over a run says how much of
    the machine's stalls were the VM's; busy and idle are sampled at the kernel's tick
    (250 Hz here, CONFIG_TICK_CPU_ACCOUNTING), which a 1 kHz loop aliases: not a measure of
    a realtime run's load."""
    if stat_text is None:
        stat_text = Path("/proc/stat").read_text()
    fields = stat_text.splitlines()[0].split()
    if fields[0] != "cpu" or len(fields) < 9:
        raise ValueError(f"not /proc/stat's total line: {stat_text.splitlines()[0]!r}")
    user, nice, system, idle, iowait, irq, softirq, steal = (int(x) for x in fields[1:9])
    tick = os.sysconf("SC_CLK_TCK")
    return {"busy": (user + nice + system + irq + softirq) / tick, "idle": (idle + iowait) / tick,
            "steal": steal / tick}


def measure(duration_s: float, rt_priority: int = 0) -> dict:
    """Run the bare loop in this process (SCHED_FIFO at ``rt_priority`` if > 0 and allowed;
    if not, at normal priority, and ``rt_priority`` in the result says 0)."""
    if rt_priority > 0 and (refusal := fifo_refusal(rt_priority)) is not None:
        print(f"timer_floor: {refusal}; normal priority", file=sys.stderr)
        rt_priority = 0
    n = int(round(duration_s * RATE_HZ))
    lateness = np.empty(n)
    loop = FixedRateLoop(RATE_HZ, CATCH_UP)
    loop.start()
    for k in range(n):
        tick = loop.next()
        lateness[k] = tick.lateness_ns * 1e-9
    missed = loop.missed_periods
    stalls = int(np.count_nonzero((lateness[1:] > 0.010) & (lateness[:-1] <= 0.010)))
    return {"ticks": n, "rt_priority": rt_priority, "missed_periods": missed,
            "missed_fraction": missed / n, "stalls_over_10ms": stalls,
            "lateness_us": {"p50": float(np.percentile(lateness, 50) * 1e6),
                            "p99": float(np.percentile(lateness, 99) * 1e6),
                            "max": float(lateness.max() * 1e6)}}


def floor_in_subprocess(script, duration_s: float, rt_priority: int, cpu_latency_us: int | None,
                        slack_s: float) -> dict:
    """A floor benchmark (this one, rig_floor.py) run with ``--json`` in a fresh process, so the
    priority applies to its run alone; its result. ``slack_s``: its start-up and end, beyond
    twice the duration, before it counts as hung."""
    latency = "off" if cpu_latency_us is None else str(cpu_latency_us)
    out = subprocess.run([sys.executable, str(Path(script).resolve()), "--duration", str(duration_s),
                          "--rt-priority", str(rt_priority), "--cpu-latency", latency, "--json"],
                         capture_output=True, text=True, check=True, timeout=duration_s * 2 + slack_s)
    return json.loads(out.stdout)


def measure_in_subprocess(duration_s: float, rt_priority: int = 0, cpu_latency_us: int | None = None) -> dict:
    """The same in a fresh process, so the priority applies to the loop alone."""
    return floor_in_subprocess(__file__, duration_s, rt_priority, cpu_latency_us, slack_s=60)


def describe(floor: dict) -> str:
    lat = floor["lateness_us"]
    settings = (f"SCHED_FIFO {floor['rt_priority']}" if floor["rt_priority"] else "normal") + " priority"
    if floor.get("cpu_latency_us") is not None:
        settings += f", CPU latency {floor['cpu_latency_us']} us"
    return (f"bare 1 kHz timer loop ({settings}), {floor['ticks']} ticks: "
            f"missed {floor['missed_periods']} "
            f"({100 * floor['missed_fraction']:.3f} %), stalls > 10 ms {floor['stalls_over_10ms']}, "
            f"lateness p50 {lat['p50']:.0f} us, p99 {lat['p99']:.0f} us, max {lat['max'] / 1e3:.1f} ms")


def main() -> int:
    parser = CommandLine(prog="timer_floor.py", description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=positive_float, default=60.0)
    parser.add_argument("--rt-priority", type=int_in(0, 99), default=0,
                        help="SCHED_FIFO priority (0: normal)")
    parser.add_argument("--cpu-latency", type=off_or(int_in(0, cpu_latency.MAX_US)), default=None,
                        help="hold /dev/cpu_dma_latency at this many us during the loop (default off)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    floor = cpu_latency.held_or_exit(args.cpu_latency, lambda: measure(args.duration, args.rt_priority),
                                     "timer_floor")
    floor["cpu_latency_us"] = args.cpu_latency
    print(json.dumps(floor) if args.json else describe(floor))
    return 0


if __name__ == "__main__":
    sys.exit(main())
