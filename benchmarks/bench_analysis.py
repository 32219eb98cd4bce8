"""Speed and memory of the bag analysis: a 4 s bag, and a long 1 kHz bag beside its floor.

    .venv/bin/python benchmarks/bench_analysis.py [--minutes 10] [--keep DIR] [--baseline REV]

Targets: a 4 s bag analyses in under 2 s and a 10-minute 1 kHz bag (600 000 samples,
3.6 M messages) in at most 5 s, each the whole ``python -m analysis report BAG --json``
command (interpreter start and imports included), with peak RSS flat in the bag's
length. Printed beside it: the floor, the same bag only read and decompressed (no
CRC, no record parsing, no decoding), and the analysis' time as a multiple of it.
``--baseline REV`` runs the same command with the analysis of git revision REV (its
tree exported to a temporary directory, run with this interpreter) on the same bag,
for the speed-up. ``--plots`` on the long bag is timed too.

Bags are written with the rosbags rosbag2 writer (analysis.synthetic): the 4 s paper
trial, and the same trial played back-to-back to make the long one. Each command runs
in a fresh process; the peak RSS of the analysis alone is read from /proc/self/status
(VmHWM) after resetting it once the imports are done.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

CHILD = """
import sys, time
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
start = time.perf_counter()
if sys.argv[1] == "--floor":  # read and decompress only
    bag = analysis.bag.open_bag(sys.argv[2])
    size = sum(len(records) for records in bag.raw_chunks())
    rc = 0
else:
    rc = analysis.__main__.main(sys.argv[1:])
took = time.perf_counter() - start
print(imported, hwm_kib(), int(reset), took, file=sys.stderr)
sys.exit(rc)
"""


def run_measured(args, cwd: Path = REPO) -> tuple[float, float, float, float]:
    """Whole-command wall time (s), peak RSS after imports and of the work itself (MiB), and
    the work's own time (s, after the imports)."""
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", CHILD, *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, check=False)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise SystemExit(f"bench_analysis: {args} failed:\n{proc.stderr[-2000:]}")
    imported, peak, reset, took = proc.stderr.strip().splitlines()[-1].split()
    if not int(reset):
        print("note: /proc/self/clear_refs not writable; peak includes the imports")
    return wall, int(imported) / 1024, int(peak) / 1024, float(took)


def export_revision(rev: str, into: Path) -> Path:
    """The tree of git revision ``rev`` written under ``into``."""
    archive = subprocess.run(["git", "-C", str(REPO), "archive", "--format=tar", rev], capture_output=True,
                             check=False)
    if archive.returncode != 0:
        raise SystemExit(f"bench_analysis: --baseline {rev}: {archive.stderr.decode().strip()}")
    with tempfile.TemporaryFile() as handle:
        handle.write(archive.stdout)
        handle.seek(0)
        with tarfile.open(fileobj=handle) as tar:
            tar.extractall(into, filter="data")
    return into


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0, help="length of the long bag")
    parser.add_argument("--keep", type=Path, help="write the bags here and keep them")
    parser.add_argument("--baseline", metavar="REV", help="also time the analysis of git revision REV")
    args = parser.parse_args()
    if not args.minutes > 0:
        parser.error(f"--minutes {args.minutes}: must be > 0")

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
            print(f"wrote the {repeat * 4} s bag in {time.perf_counter() - start:.0f} s")
        size_mib = sum(f.stat().st_size for f in long.iterdir()) / 2**20
        samples = repeat * 4000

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

        run_measured(["--floor", long])  # the long bag into the page cache
        floor = min(run_measured(["--floor", long])[3] for _ in range(2))
        long_runs = [run_measured(["report", long, "--json"]) for _ in range(2)]
        w, base_long, peak_long, took = min(long_runs)
        print(f"{repeat * 4} s bag ({samples:,} samples, {samples * 6 + samples // 100:,} messages, "
              f"{size_mib:.0f} MiB): {w:.2f} s wall, whole command (best of 2; target ≤ 5 s), "
              f"{samples / w:,.0f} samples/s; the analysis itself {took:.2f} s")
        print(f"  floor (the same bag read and decompressed only): {floor:.2f} s; "
              f"the analysis takes {took / floor:.1f}x the floor")
        print(f"  RSS {base_long:.1f} MiB after imports, peak during the analysis {peak_long:.1f} MiB "
              f"(4 s bag: {peak:.1f} MiB; target: about the same)")
        with tempfile.TemporaryDirectory() as plots:
            w_plots = run_measured(["report", long, "--plots", plots])[0]
            print(f"  with --plots (figures of at most 20 000 samples per line): {w_plots:.2f} s wall")
        if args.baseline:
            with tempfile.TemporaryDirectory() as old:
                tree = export_revision(args.baseline, Path(old))
                w_old = run_measured(["report", long, "--json"], cwd=tree)[0]
            print(f"  the analysis of {args.baseline} on the same bag: {w_old:.1f} s wall; "
                  f"this one is {w_old / w:.1f}x faster")
        print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
