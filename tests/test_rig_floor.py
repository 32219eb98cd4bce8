"""benchmarks/rig_floor.py: the emulator answered by a bare link peer, for real (no timing
asserted: the figures are the benchmark's), its command line, and bench_bridge's flag for it."""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks import rig_floor
from benchmarks.bench_bridge import parse_args
from stack_common.cli_args import int_in, off_or

pytestmark = pytest.mark.processes  # starts the emulator (make test-fast skips it)


def test_a_short_floor_run_answers_the_emulator_and_reads_its_round_trip():
    floor = rig_floor.measure_held(1.0, rt_priority=0, cpu_latency_us=None)
    assert floor["states"] > 100 and floor["answered"] == floor["states"]
    rt, peer = floor["round_trip_us"], floor["peer_answer_us"]
    # The emulator timed the commands that answered its states (the hand-shake's SAFE ones
    # answer nothing): about one per state.
    assert floor["answered"] - 5 <= rt["count"] <= floor["answered"]
    assert 0 < rt["p50"] <= rt["p99"] <= rt["max"]
    assert 0 < peer["p50"] <= peer["p99"] <= peer["max"]
    assert floor["end_stops"] == 0  # the posture hold kept the leg in travel
    assert floor["closes"] == 1  # the session ended as the bridge ends it
    line = rig_floor.describe(floor)
    assert "round trip p50" in line and "normal priority" in line and f"{floor['answered']} states" in line


FLOORS = Path(rig_floor.__file__).parent
COMMON_BAD = [(["--rt-priority", "100"], "--rt-priority"), (["--rt-priority", "high"], "--rt-priority"),
              (["--cpu-latency", "-1"], "--cpu-latency"), (["--cpu-latency", "soon"], "--cpu-latency"),
              (["--colour"], "--colour")]
LENGTH_BAD = {"rig_floor.py": [(["--duration", "0"], "--duration"), (["--duration", "nan"], "--duration")],
              "timer_floor.py": [(["--duration", "0"], "--duration"), (["--duration", "inf"], "--duration")],
              "bench_gap.py": [(["--repeats", "9"], "--repeats"), (["--repeats", "many"], "--repeats")]}


@pytest.mark.parametrize(("script", "flags", "named"), [
    (script, flags, named) for script, own in LENGTH_BAD.items() for flags, named in [*own, *COMMON_BAD]])
def test_a_bad_flag_of_a_floor_benchmark_exits_2_naming_it_before_any_work(script, flags, named):
    """The rig floor, the timer floor and bench_gap share their flags' types (cli_args)."""
    out = subprocess.run([sys.executable, str(FLOORS / script), *flags],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and out.stdout == ""
    assert out.stderr.count("\n") == 1 and named in out.stderr and f"{script}: error:" in out.stderr


def test_bench_bridge_takes_the_floors_length_and_refuses_a_bad_one(capsys):
    off = ["--cpu-latency", "off"]  # parse_args tries a held value at once
    assert parse_args(off).rig_floor == 20.0
    assert parse_args([*off, "--rig-floor", "0"]).rig_floor == 0.0
    for bad in ("-1", "inf", "a while"):
        with pytest.raises(SystemExit) as exit_:
            parse_args([*off, "--rig-floor", bad])
        assert exit_.value.code == 2 and "--rig-floor" in capsys.readouterr().err


def test_whole_numbers_in_a_range_and_off():
    parse = off_or(int_in(0, 99))
    assert parse("off") is None and parse("0") == 0 and parse("99") == 99
    for bad, why in (("100", "0..99"), ("-1", "0..99"), ("1.5", "whole number"), ("Off", "whole number")):
        with pytest.raises(argparse.ArgumentTypeError, match=why):
            parse(bad)
