"""The real-time loop's figures (printed, never asserted): see docs/ros_stack.md.

    .venv/bin/python benchmarks/bench_rtloop.py [--duration 60] [--domain-id N] [--study S]
                                                [--profile] [--json]

One go, each run right after the other (the machine's stalls change minute to minute):

1. ``floor``: benchmarks/timer_floor.py for ``--duration`` at the loop's defaults
   (SCHED_FIFO 50, /dev/cpu_dma_latency held at 0): what a bare 1 kHz loop misses;
2. ``composed``: ``launch.sh --mode realtime --duration D`` with every default (the sim and
   the controller in one process, the loop in one thread); ``--profile``: with each tick's
   timestamps, summarised per stage of the critical path;
3. ``distributed``: the same with ``--topology distributed`` (every node its own process);
4. ``--study S``: the composed loop for S seconds in each thread layout and GIL switch
   interval (``CONTROL_LOOP_ARGS``; ``--variants 0,1,..`` picks rows of ``STUDY``),
   ``--repeat R`` rounds interleaved (a minute's stalls fall on every variant alike), with
   a floor of S seconds before each round; the medians over the rounds are printed.

A run that ends early (in realtime the leg can be lost: the distributed topology with the
paper's gains does not survive a run of late commands) is a figure, not a crash: its line
gives launch.sh's reason and the figures up to it.

Targets: composed missed periods ≤ the floor's + 0.05 percentage points, state→command
p99 ≤ 250 µs and p50 ≤ 100 µs.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from benchmarks.bench_ros import launch  # noqa: E402
from benchmarks.timer_floor import describe, measure_in_subprocess  # noqa: E402

RT_PRIORITY = 50  # launch.sh's realtime defaults
CPU_LATENCY_US = 0
# (name, CONTROL_LOOP_ARGS) of the --study runs: each row names every setting it changes
# from the process's defaults (control_loop.process: observers in their own thread and the
# executor's thread, both SCHED_FIFO one below the loop; the GIL switch interval).
STUDY = (
    ("defaults", ""),
    ("switch interval 5000 us (CPython's own)", "--switch-interval-us 5000"),
    ("switch interval 1000 us", "--switch-interval-us 1000"),
    ("switch interval 200 us", "--switch-interval-us 200"),
    ("switch interval 50 us", "--switch-interval-us 50"),
    ("executor thread at normal priority", "--executor-priority normal"),
    ("observers' thread at normal priority", "--observer-priority normal"),
    ("observers published inline by the loop thread", "--observers inline"),
    ("asynchronous publication (Fast DDS sends from its own thread)", "--publication asynchronous"),
)
STAGES = (("wake-up (deadline → woke)", "deadline", "woke"), ("read (sample k)", "woke", "read"),
          ("update (control law)", "read", "answered"), ("write (plant period)", "answered", "integrated"),
          ("hand-over to observers", "integrated", "handed_over"),
          ("state → command", "woke", "answered"))


def realtime(domain_id: int, duration: float, *extra: str, loop_args: str = "", topology="composed") -> dict:
    env = {"CONTROL_LOOP_ARGS": loop_args} if loop_args else None
    r = launch(domain_id, duration, "--mode", "realtime", *extra, env=env, topology=topology,
               may_end_early=True)
    plant = r.pop("plant")
    r["missed_fraction"] = r["missed_periods"] / max(r["steps"], 1)
    for key in ("tick_lateness_p50_us", "tick_lateness_p99_us", "observer_drops", "observer_busy_s",
                "loop_priority"):
        if key in plant:
            r[key] = plant[key]
    return r


def profile_summary(path: Path) -> dict:
    data = np.load(path)
    points = [str(p) for p in data["points"]]
    ticks = data["ticks"]
    ticks = ticks[~np.isnan(ticks[:, 0])]  # sample 0 (the hand-shake) has no deadline
    col = {name: ticks[:, i] for i, name in enumerate(points)}
    out = {"ticks": int(len(ticks))}
    critical = col["answered"] - col["woke"]
    slow = critical >= np.percentile(critical, 99)
    for label, a, b in STAGES:
        d = (col[b] - col[a]) * 1e6
        out[label] = {"p50_us": float(np.percentile(d, 50)), "p99_us": float(np.percentile(d, 99)),
                      "max_us": float(d.max()), "mean_in_slowest_1pct_us": float(d[slow].mean())}
    return out


def floor(duration: float) -> dict:
    return measure_in_subprocess(duration, RT_PRIORITY, CPU_LATENCY_US)


def line(name: str, r: dict, base: dict | None = None) -> str:
    text = (f"{name}: {r['steps']} steps, missed {r['missed_periods']} ({100 * r['missed_fraction']:.3f} %"
            + (f", floor + {100 * (r['missed_fraction'] - base['missed_fraction']):.3f} pp" if base else "")
            + f"), late commands {r['late_commands']}, state->command p50 {r['latency_p50_us']:.0f} us, "
            f"p99 {r['latency_p99_us']:.0f} us, max {r['latency_max_us']:.0f} us; worst tick "
            f"{r['max_tick_lateness_us'] / 1e3:.1f} ms")
    if "tick_lateness_p99_us" in r:
        text += f", tick wake-up p50/p99 {r['tick_lateness_p50_us']}/{r['tick_lateness_p99_us']} us"
    if "observer_drops" in r:
        text += f", observer drops {r['observer_drops']}, busy {r.get('observer_busy_s', '?')} s"
    text += f"; bag {r['bag_joint_states']} states, {r['bag_missing_samples']} incomplete"
    return text + (f"; ENDED EARLY: {r['ended']}" if r.get("ended") else "")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--domain-id", type=int, default=int(os.environ.get("BENCH_ROS_DOMAIN_ID", 58)))
    parser.add_argument("--study", type=float, default=0.0, help="seconds per thread-layout run (0: none)")
    parser.add_argument("--repeat", type=int, default=1, help="rounds of the study, interleaved")
    parser.add_argument("--variants", default="", help="rows of STUDY to run, e.g. 0,1,6 (default: all)")
    parser.add_argument("--skip-main", action="store_true", help="the study only")
    parser.add_argument("--profile", action="store_true", help="profile the composed run's ticks")
    parser.add_argument("--skip-distributed", action="store_true")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    if not args.duration > 0 or args.study < 0:
        parser.error("--duration must be > 0 and --study >= 0")
    variants = [STUDY[int(i)] for i in args.variants.split(",")] if args.variants else list(STUDY)
    results: dict = {"load_average": os.getloadavg()}
    if not args.skip_main:
        results["floor"] = floor(args.duration)
        profile = Path(tempfile.mkdtemp(prefix="bench_rtloop_")) / "ticks.npz" if args.profile else None
        results["composed"] = realtime(args.domain_id, args.duration,
                                       loop_args=f"--profile {profile}" if profile else "")
        if profile is not None:
            results["composed_profile"] = profile_summary(profile)
        if not args.skip_distributed:
            results["distributed"] = realtime(args.domain_id, args.duration, topology="distributed")
    if args.study:
        results["study_floors"] = []
        results["study"] = {name: [] for name, _ in variants}
        for _ in range(max(args.repeat, 1)):
            results["study_floors"].append(floor(args.study))
            for name, loop_args in variants:
                results["study"][name].append(realtime(args.domain_id, args.study, loop_args=loop_args))
    if args.json:
        print(json.dumps(results, indent=2))
        return 0
    print(f"load average {results['load_average']}")
    if "floor" in results:
        base = results["floor"]
        print(describe(base))
        print(line("composed (defaults)", results["composed"], base))
        if "distributed" in results:
            print(line("distributed (--topology distributed)", results["distributed"], base))
    if "composed_profile" in results:
        prof = results["composed_profile"]
        print(f"composed loop, {prof['ticks']} ticks, per stage (us): "
              "p50 / p99 / max / mean in the slowest 1 %")
        for label, *_ in STAGES:
            s = prof[label]
            print(f"  {label}: {s['p50_us']:.1f} / {s['p99_us']:.1f} / {s['max_us']:.0f} / "
                  f"{s['mean_in_slowest_1pct_us']:.1f}")
    if args.study:
        for floor_run in results["study_floors"]:
            print("  " + describe(floor_run))
        for name, runs in results["study"].items():
            for r in runs:
                print(line(f"  {name}", r))
            if len(runs) > 1:
                med = {key: float(np.median([r[key] for r in runs]))
                       for key in ("missed_fraction", "latency_p50_us", "latency_p99_us")}
                med_wake = np.median([float(r.get("tick_lateness_p99_us", "nan")) for r in runs])
                print(f"  {name}: median of {len(runs)}: missed {100 * med['missed_fraction']:.3f} %, "
                      f"p50 {med['latency_p50_us']:.0f} us, p99 {med['latency_p99_us']:.0f} us, "
                      f"tick wake-up p99 {med_wake:.0f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())
