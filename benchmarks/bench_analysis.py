"""Speed and memory of the bag analysis (issue 5): a 4 s bag, and a long 1 kHz bag.

    .venv/bin/python benchmarks/bench_analysis.py [--minutes 10] [--keep DIR]

Targets: a 4 s bag analyses in under 2 s (the whole ``python -m analysis report``
command, interpreter start and imports included); a 10-minute 1 kHz bag streams in
bounded memory (peak RSS about that of the 4 s bag, not ten-minutes' worth of
messages). Bags are written with the rosbags rosbag2 writer (analysis.synthetic):
the 4 s paper trial, and the same trial played back-to-back to make the long one.
Each analysis runs in a fresh process; the peak RSS of the analysis alone is read from
/proc/self/status (VmHWM) after resetting it once the imports are done.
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


CHILD = """
import sys
from pathlib import Path
import analysis.trial, analysis.bag, analysis.__main__  # imports (numba kernels) before the mark

def hwm_kib():
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1])

imported = hwm_kib()
try:
    Path("/proc/self/clear_refs").write_text("5")  # reset the peak: measure the analysis alone
    reset = True
except OSError:
    reset = False
rc = analysis.__main__.main(sys.argv[1:])
print(imported, hwm_kib(), int(reset), file=sys.stderr)
sys.exit(rc)
"""


def run_measured(args) -> tuple[float, float, float]:
    """Wall time (s), peak RSS after imports and peak RSS of the analysis itself (MiB)."""
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", CHILD, *map(str, args)], cwd=REPO,
                          capture_output=True, text=True, check=True)
    wall = time.perf_counter() - start
    imported, peak, reset = (int(v) for v in proc.stderr.strip().splitlines()[-1].split())
    if not reset:
        print("note: /proc/self/clear_refs not writable; peak includes the imports")
    return wall, imported / 1024, peak / 1024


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
        runs = [run_measured(["report", short, "--json"]) for _ in range(3)]
        wall = min(r[0] for r in runs)
        base, peak = min(r[1] for r in runs), min(r[2] for r in runs)
        print(f"4 s bag, `python -m analysis report BAG --json`: {wall:.2f} s wall "
              f"(best of 3, interpreter start and imports included; target < 2 s); "
              f"RSS {base:.1f} MiB after imports, peak during the analysis {peak:.1f} MiB")
        with tempfile.TemporaryDirectory() as plots:
            w = run_measured(["report", short, "--plots", plots])[0]
            print(f"4 s bag with --plots (6 PNGs + report.md): {w:.2f} s wall")

        w, base_long, peak_long = run_measured(["report", long, "--json"])
        samples = repeat * 4000
        print(f"{repeat * 4} s bag ({samples:,} samples): {w:.1f} s wall ({samples / w:,.0f} samples/s); "
              f"RSS {base_long:.1f} MiB after imports, peak during the analysis {peak_long:.1f} MiB "
              f"(4 s bag: {peak:.1f} MiB; target: about the same)")
        print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
