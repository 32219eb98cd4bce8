"""The recorder's flush: what it costs, and what a kill -9 of the recorder loses.

    .venv/bin/python benchmarks/bench_recorder.py [--seconds 20] [--repeat 3]
                                                  [--kills N] [--background-nice 10] [--domain-id 57]

Cost: the messages are the stack's own (the contract's seven topics, CDR from the core's
closed-loop trial, ``analysis.synthetic.trial_messages``), written through
``recorder.bag.BagWriter`` as the recorder writes them, its clock stepped with the
messages' stamps as in a real-time 1 kHz trial. Each period runs in turn, ``--repeat``
times interleaved; the figure is the best CPU time (process time: compression, the
writes, the fsyncs' CPU, metadata.yaml) per second of trial. ``inf`` is the chunk-size
rule alone (768 KiB).

Loss (``--kills N``): N ``launch.sh`` trials per mode (realtime, lockstep); about 2.5 s
into each, the recorder gets SIGKILL, ``recorder repair`` finishes its bag, and the
figure is how long before the kill the newest message on disk was received (the bound:
the flush period plus a drain period, when the recorder is not starved of CPU) and the
samples kept of those sent. Needs its own ROS domain (``--domain-id``).
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml
from mcap.reader import make_reader

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from analysis.synthetic import trial_messages  # noqa: E402
from prosthesis_core.closed_loop import ClosedLoopSettings, simulate  # noqa: E402
from recorder.bag import FLUSH_PERIOD_S, BagWriter  # noqa: E402
from recorder.repair import repair_bag  # noqa: E402
from stack_common.cli_args import non_negative_int, positive_int  # noqa: E402
from stack_common.contract import TOPICS  # noqa: E402
from stack_contract.cdr import read_joint_state  # noqa: E402
from stack_contract.names import DEFAULT_RATE_HZ, JOINT_STATES, resolve, sample_from_ns  # noqa: E402
from tests.ros_helpers import processes_on_domain  # noqa: E402

PERIODS_S = (math.inf, 1.0, 0.2, 0.05)


def record(messages, directory: Path, period_s: float) -> tuple[float, int, int]:
    """(CPU seconds, file bytes, flushes) of writing ``messages`` into a new bag."""
    clock = [0.0]
    types = {resolve(name): msg_type for name, msg_type, _ in TOPICS}  # the bag's root names
    start = time.process_time()
    bag = BagWriter(directory, flush_period_s=period_s, clock=lambda: clock[0])
    topics = {}
    for topic, log_time, payload in messages:
        clock[0] = log_time / 1e9
        channel = topics.get(topic) or topics.setdefault(topic, bag.add_topic(topic, types[topic], []))
        bag.write(channel, payload, log_time, log_time)
        bag.flush_if_due()
    bag.close()
    cpu = time.process_time() - start
    return cpu, (directory / bag.file_name).stat().st_size, bag.flushes


def joint_states_flushed(bag: Path) -> int:
    try:
        meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        return sum(t["message_count"] for t in meta["topics_with_message_count"] or []
                   if t["topic_metadata"]["name"] == JOINT_STATES)
    except (OSError, TypeError, KeyError, yaml.YAMLError):
        return 0


def kill_run(mode: str, bag: Path, domain_id: int, nice: int) -> dict:
    """One trial whose recorder is killed about 2.5 s in; what the repaired bag kept."""
    launch = ["bash", str(REPO / "ros2_ws" / "launch.sh"), "--mode", mode, "--duration", "60",
              "--domain-id", str(domain_id), "--bag", str(bag), "--background-nice", str(nice)]
    proc = subprocess.Popen(launch, cwd=REPO,
                            env={**os.environ, "PYTHON": sys.executable},
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while joint_states_flushed(bag) <= 100:  # past sample 0's hand-shake: the trial runs
            if time.monotonic() > deadline or proc.poll() is not None:
                raise RuntimeError(f"{mode}: the trial did not start (launch.sh exit {proc.poll()})")
            time.sleep(0.02)
        time.sleep(2.5)
        pids = processes_on_domain(domain_id, "recorder")
        if len(pids) != 1:
            raise RuntimeError(f"{mode}: {len(pids)} recorder processes on domain {domain_id}, not one")
        (pid,) = pids
        killed_ns = time.time_ns()
        os.kill(pid, signal.SIGKILL)
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    repair_bag(bag)
    newest, joint = 0, []
    with next(bag.glob("*.mcap")).open("rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            newest = max(newest, message.log_time)
            if channel.topic == JOINT_STATES:
                joint.append((message.log_time, read_joint_state(message.data).stamp_ns))
    received = np.array([t for t, _ in joint])
    samples = [sample_from_ns(stamp, DEFAULT_RATE_HZ) for _, stamp in joint]
    lost_s = (killed_ns - newest) / 1e9
    recent = received[received > received[-1] - 500_000_000]  # the rate just before the kill
    per_s = (len(recent) - 1) / ((recent[-1] - recent[0]) / 1e9)
    sent = len(samples) + per_s * max(lost_s, 0.0)
    holes = len(samples) != samples[-1] + 1
    return {"mode": mode, "sent": sent, "kept": len(samples), "lost_ms": lost_s * 1e3, "per_s": per_s,
            "holes": holes}


def kills(n: int, domain_id: int, nice: int) -> None:
    print(f"kill -9 of the recorder (niced {nice}) about 2.5 s into a trial; bound "
          f"{FLUSH_PERIOD_S * 1e3:.0f} ms + a drain period")
    print(f"{'mode':>9} {'killed at':>10} {'kept':>6} {'kept %':>7} {'newest on disk':>15} {'samples/s':>10}")
    with tempfile.TemporaryDirectory(prefix="bench_recorder_kill_") as tmp:
        for run in range(n):
            for mode in ("realtime", "lockstep"):
                r = kill_run(mode, Path(tmp) / f"{mode}{run}", domain_id, nice)
                print(f"{mode:>9} {r['sent']:>10.0f} {r['kept']:>6d} {r['kept'] / r['sent']:>7.1%} "
                      f"{r['lost_ms']:>12.0f} ms {r['per_s']:>10.0f}"
                      + ("  (samples missing inside: the middleware's loss)" if r["holes"] else ""))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=positive_int, default=20,
                        help="trial seconds written per run, rounded up to whole 4 s trials")
    parser.add_argument("--repeat", type=positive_int, default=3)
    parser.add_argument("--kills", type=non_negative_int, default=0, metavar="N",
                        help="also kill the recorder of N trials per mode (launch.sh; ~30 s each)")
    parser.add_argument("--domain-id", type=non_negative_int, default=57, help="0..232")
    parser.add_argument("--background-nice", type=non_negative_int, default=10,
                        help="the recorder's niceness in the --kills trials (launch.sh's option, 0..19)")
    args = parser.parse_args(argv)
    if args.domain_id > 232:
        parser.error(f"--domain-id must be 0..232, got {args.domain_id}")
    if args.background_nice > 19:
        parser.error(f"--background-nice must be 0..19, got {args.background_nice}")
    trials = math.ceil(args.seconds / 4)
    result = simulate(settings=ClosedLoopSettings(duration_s=4.0))
    messages = list(trial_messages(result, repeat=trials))
    seconds = len(result.t) * trials / result.settings.rate_hz
    best: dict[float, tuple[float, int, int]] = {}
    with tempfile.TemporaryDirectory(prefix="bench_recorder_") as tmp:
        for run in range(args.repeat):
            for period in PERIODS_S:
                directory = Path(tmp) / f"run{run}_{period}"
                figures = record(messages, directory, period)
                shutil.rmtree(directory)
                if period not in best or figures[0] < best[period][0]:
                    best[period] = figures
    base_cpu, base_size, _ = best[math.inf]
    print(f"{len(messages)} messages, {seconds:.0f} s of a 1 kHz trial; best of {args.repeat}")
    print(f"{'flush period':>12} {'flushes':>8} {'CPU ms/s':>9} {'vs inf':>8} {'bytes/s':>9} {'vs inf':>7}")
    for period in PERIODS_S:
        cpu, size, flushes = best[period]
        extra_ms = (cpu - base_cpu) / seconds * 1e3
        print(f"{period:>10g} s {flushes:>8d} {cpu / seconds * 1e3:>9.2f} {extra_ms:>+8.2f} "
              f"{size / seconds:>9.0f} {size / base_size - 1:>+7.1%}")
    if args.kills:
        kills(args.kills, args.domain_id, args.background_nice)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
