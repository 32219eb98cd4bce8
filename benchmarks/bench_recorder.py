"""What the recorder's periodic flush costs: CPU, file size and flush count by flush period.

    .venv/bin/python benchmarks/bench_recorder.py [--seconds 20] [--repeat 3]

The messages are the stack's own (the contract's seven topics, CDR from the core's
closed-loop trial, ``analysis.synthetic.trial_messages``), written through
``recorder.bag.BagWriter`` as the recorder writes them, its clock stepped with the
messages' stamps as in a real-time 1 kHz trial. Each period runs in turn, ``--repeat``
times interleaved; the figure is the best CPU time (process time: compression, the
writes, the fsyncs' CPU, metadata.yaml) per second of trial. ``inf`` is the chunk-size
rule alone (768 KiB), as the recorder wrote before it flushed on time.
"""

from __future__ import annotations

import argparse
import math
import shutil
import tempfile
import time
from pathlib import Path

from analysis.synthetic import trial_messages
from prosthesis_core.closed_loop import ClosedLoopSettings, simulate
from recorder.bag import BagWriter
from stack_common.cli_args import positive_int
from stack_common.contract import TOPICS

PERIODS_S = (math.inf, 1.0, 0.2, 0.05)


def record(messages, directory: Path, period_s: float) -> tuple[float, int, int]:
    """(CPU seconds, file bytes, flushes) of writing ``messages`` into a new bag."""
    clock = [0.0]
    types = {name: msg_type for name, msg_type, _ in TOPICS}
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


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=positive_int, default=20,
                        help="trial seconds written per run, rounded up to whole 4 s trials")
    parser.add_argument("--repeat", type=positive_int, default=3)
    args = parser.parse_args(argv)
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
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
