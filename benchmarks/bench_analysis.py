"""Speed and memory of the bag analysis (issue 5): a 4 s bag, and a long 1 kHz bag.

    .venv/bin/python benchmarks/bench_analysis.py [--minutes 10] [--keep DIR]

Targets: a 4 s bag analyses in under 2 s (the whole ``python -m analysis report``
command, interpreter start and imports included); a 10-minute 1 kHz bag streams in
bounded memory (peak RSS about that of the 4 s bag, not ten-minutes' worth of
messages). Bags are written with the rosbags rosbag2 writer (analysis.synthetic):
the 4 s paper trial, and the same trial played back-to-back to make the long one.
Each analysis runs in a fresh process; its peak RSS is read from getrusage.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def run_measured(args) -> tuple[float, float]:
    """Wall time (s) and peak RSS (MiB) of one child process."""
    code = ("import resource, sys; sys.argv = ['analysis'] + sys.argv[1:];"
            "from analysis.__main__ import main; rc = main(sys.argv[1:]);"
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr); sys.exit(rc)")
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", code, *map(str, args)], cwd=REPO,
                          capture_output=True, text=True, check=True)
    wall = time.perf_counter() - start
    rss_kib = int(proc.stderr.strip().splitlines()[-1])
    return wall, rss_kib / 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0, help="length of the long bag")
    parser.add_argument("--keep", type=Path, help="write the bags here and keep them")
    args = parser.parse_args()

    from analysis.synthetic import write_trial_bag
    from prosthesis_core.closed_loop import ClosedLoopSettings, simulate

    trial = simulate(settings=ClosedLoopSettings())
    with tempfile.TemporaryDirectory() as tmp:
        root = args.keep or Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        short = root / "bench_4s"
        if not short.exists():
            write_trial_bag(short, trial)
        repeat = max(1, round(args.minutes * 60 / 4))
        long = root / f"bench_{repeat * 4}s"
        if not long.exists():
            start = time.perf_counter()
            write_trial_bag(long, trial, repeat=repeat)
            size_mib = sum(f.stat().st_size for f in long.iterdir()) / 2**20
            print(f"wrote the {repeat * 4} s bag ({size_mib:.0f} MiB, "
                  f"{repeat * 4000 * 6:,} messages) in {time.perf_counter() - start:.0f} s")

        run_measured(["report", short, "--json"])  # warm the numba cache and the page cache
        walls = [run_measured(["report", short, "--json"]) for _ in range(3)]
        wall = min(w for w, _ in walls)
        rss = min(r for _, r in walls)
        print(f"4 s bag, `python -m analysis report BAG --json`: {wall:.2f} s wall "
              f"(best of 3; target < 2 s), peak RSS {rss:.0f} MiB")
        with tempfile.TemporaryDirectory() as plots:
            w, _ = run_measured(["report", short, "--plots", plots])
            print(f"4 s bag with --plots (6 PNGs + report.md): {w:.2f} s wall")

        w, r = run_measured(["report", long, "--json"])
        samples = repeat * 4000
        print(f"{repeat * 4} s bag ({samples:,} samples): {w:.1f} s wall "
              f"({samples / w:,.0f} samples/s), peak RSS {r:.0f} MiB "
              f"(4 s bag: {rss:.0f} MiB; target: about the same)")
        print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
