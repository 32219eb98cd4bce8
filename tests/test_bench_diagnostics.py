"""benchmarks/bench_diagnostics.py: its flags, and that it measures each way of a report."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parent.parent / "benchmarks" / "bench_diagnostics.py"


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(BENCH), *args], capture_output=True, text=True, timeout=120)


def test_a_bad_flag_exits_2_naming_it():
    for args, named in ((["--values", "0"], "--values"), (["--domain-id", "300"], "--domain-id"),
                        (["--values", "many"], "--values")):
        r = run(*args)
        assert r.returncode == 2 and named in r.stderr and r.stdout == ""


def test_it_times_the_percentiles_and_both_ways_of_a_report():
    r = run("--values", "5", "--domain-id", "96", "--json")
    assert r.returncode == 0, r.stderr
    figures = json.loads(r.stdout)
    assert figures["values"] == 5
    for key in ("percentiles_us", "cdr_write_us", "cdr_write_and_publish_us", "rclpy_message_build_us",
                "rclpy_message_build_and_publish_us"):
        assert 0 < figures[key] < 1e5, key
