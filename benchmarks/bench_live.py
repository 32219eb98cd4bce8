"""What the live view costs the loop: the same trial with and without ``launch.sh --live``,
paired, beside the machine's bare timer loop.

    .venv/bin/python benchmarks/bench_live.py [--pairs 3] [--duration 30] [--rt-priority 50]
                                              [--cpu-latency US] [--lockstep 10] [--domain-id 165] [--json]

Each pair: ``benchmarks/timer_floor.py`` at the same settings, then a realtime trial
(``launch.sh --mode realtime``) without and with ``--live`` (the order alternates from pair
to pair), and, with ``--lockstep S``, an S-second lockstep trial without and with it. In the
``--live`` runs a client speaking the Foxglove WebSocket protocol subscribes to every
channel, as a viewer showing the whole layout would, and counts what it receives; it runs at
SCHED_IDLE as the observers do (``--viewer-nice N``: normal scheduling at nice N instead; a
Foxglove app on these two cores at normal priority competes with the loop like any other
program). ``--max-rate HZ``: the live view's ``max_rate_hz`` (default: its own, 100).
Figures: the plant's missed periods, late commands and state→command p50/p99 (its final
/diagnostics in the bag); lockstep's real-time factor.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from benchmarks.timer_floor import describe, measure_in_subprocess  # noqa: E402
from recorder.summary import summary  # noqa: E402
from stack_common import cpu_latency  # noqa: E402
from tests.foxglove_client import FoxgloveClient  # noqa: E402

PY = REPO / ".venv" / "bin" / "python"
LAUNCH = REPO / "ros2_ws" / "launch.sh"


def watch(url: str, done: threading.Event, counts: dict, nice: int | None) -> None:
    """Subscribe to every advertised channel and drain until the trial ends."""
    if nice is None:  # this thread only (Linux)
        os.sched_setscheduler(threading.get_native_id(), os.SCHED_IDLE, os.sched_param(0))
    else:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
    client = FoxgloveClient(url)
    client.pump_until(lambda: len(client.received.channels) >= 10, 10)
    client.subscribe(*client.received.channels)
    client.pump_until(done.is_set, 3600)
    counts.update({topic: len(msgs) for topic, msgs in client.received.messages.items()})
    client.close()


def trial(args, mode: str, duration_s: float, live: bool, tmp: Path, pair: int) -> dict:
    domain_id = args.domain_id
    bag = tmp / f"{pair}_{mode}_{'live' if live else 'plain'}"
    cmd = ["bash", str(LAUNCH), "--mode", mode, "--duration", str(duration_s), "--bag", str(bag),
           "--domain-id", str(domain_id)]
    if mode == "realtime" and args.rt_priority:
        cmd += ["--rt-priority", str(args.rt_priority)]
    if args.cpu_latency is not None:
        cmd += ["--cpu-latency", str(args.cpu_latency)]
    if live:
        cmd += ["--live", "0"]
    env = {**os.environ, "PYTHON": str(PY)}
    if live and args.max_rate is not None:
        env["LIVE_VIEW_ARGS"] = f"-p max_rate_hz:={args.max_rate}"
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env, cwd=REPO)
    out, done, counts, watcher = [], threading.Event(), {}, None
    for line in proc.stdout:
        out.append(line)
        match = re.search(r"live view at (ws://[\d.]+:\d+)", line)
        if match:
            watcher = threading.Thread(target=watch, args=(match[1], done, counts, args.viewer_nice),
                                       daemon=True)
            watcher.start()
    proc.wait()
    done.set()
    if watcher is not None:
        watcher.join(timeout=30)
    incomplete = "the lockstep bag is incomplete" in "".join(out)
    if proc.returncode != 0 and not incomplete:
        raise SystemExit(f"bench_live: {' '.join(cmd)} failed:\n{''.join(out)}")
    report = summary(bag)
    sim = report["sim"]
    return {"mode": mode, "live": live, "viewer_messages": sum(counts.values()),
            "bag_missing": report["missing_samples"],
            "viewer_joint_states": counts.get("/joint_states", 0),
            **{k: sim.get(k) for k in ("steps", "real_time_factor", "missed_periods", "late_commands",
                                        "state_to_command_latency_p50_us", "state_to_command_latency_p99_us",
                                        "max_tick_lateness_us")}}


def row(r: dict) -> str:
    label = f"with --live (viewer got {r['viewer_messages']} messages)" if r["live"] else "without"
    if r["bag_missing"] and r["mode"] == "lockstep":
        label += f", BAG INCOMPLETE: {r['bag_missing']} samples missing"
    if r["mode"] == "lockstep":
        return f"  lockstep {label}: real-time factor {float(r['real_time_factor']):.2f}"
    steps = int(r["steps"])
    missed = int(r["missed_periods"])
    return (f"  realtime {label}: missed {missed} ({100 * missed / steps:.3f} %), "
            f"late commands {r['late_commands']}, p50/p99 {r['state_to_command_latency_p50_us']}/"
            f"{r['state_to_command_latency_p99_us']} us, "
            f"worst tick {float(r['max_tick_lateness_us']) / 1e3:.1f} ms")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=3)
    parser.add_argument("--duration", type=float, default=30.0, help="realtime trial length, s")
    parser.add_argument("--lockstep", type=float, default=0.0, help="also S-second lockstep trials (0: none)")
    parser.add_argument("--rt-priority", type=int, default=50)
    parser.add_argument("--cpu-latency", type=int, default=None)
    parser.add_argument("--domain-id", type=int, default=165)
    parser.add_argument("--viewer-nice", type=int, default=None,
                        help="the viewer at this niceness, not SCHED_IDLE")
    parser.add_argument("--max-rate", type=float, default=None, metavar="HZ", help="live_view max_rate_hz")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    if args.pairs < 1 or not args.duration > 0 or args.lockstep < 0:
        parser.error("--pairs must be >= 1, --duration > 0 and --lockstep >= 0")
    if not 0 <= args.rt_priority <= 99:
        parser.error("--rt-priority must be 0..99")
    if args.cpu_latency is not None and not 0 <= args.cpu_latency <= cpu_latency.MAX_US:
        parser.error(f"--cpu-latency must be in 0..{cpu_latency.MAX_US}")
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for pair in range(args.pairs):
            floor = measure_in_subprocess(min(args.duration, 20.0), args.rt_priority, args.cpu_latency)
            order = (False, True) if pair % 2 == 0 else (True, False)
            runs = [trial(args, "realtime", args.duration, live, Path(tmp), pair) for live in order]
            if args.lockstep:
                runs += [trial(args, "lockstep", args.lockstep, live, Path(tmp), pair) for live in order]
            results.append({"pair": pair, "timer_floor": floor, "runs": runs})
            if not args.json:
                print(f"pair {pair}: {describe(floor)}")
                for r in runs:
                    print(row(r))
                sys.stdout.flush()
    if args.json:
        print(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
