"""The loop's own CPU (stack_common/cpu_pin.py): the plan launch.sh asks for, the wrapper it
starts the stack's other processes through, and control_loop's and launch.sh's refusals of
a bad ``--loop-cpu`` (exit 2, before anything starts). The composed bridge's threads on
their CPUs: tests/test_composed_bridge.py."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from control_loop.process import parse_options
from stack_common import cpu_pin

ROOT = Path(__file__).resolve().parent.parent
ALLOWED = cpu_pin.allowed_cpus()
TWO_CPUS = pytest.mark.skipif(len(ALLOWED) < 2, reason="one CPU: nothing to set the loop apart on")


def pin_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "stack_common.cpu_pin", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=30)


@pytest.mark.parametrize(("cpus", "text"), [({0}, "0"), ({0, 1}, "0-1"), ({0, 2, 3, 5}, "0,2-3,5"),
                                            ({1, 2, 3, 7, 8}, "1-3,7-8")])
def test_a_cpu_set_is_written_and_read_as_a_cpu_list(cpus, text):
    assert cpu_pin.cpu_list(cpus) == text
    assert cpu_pin.parse_cpu_list(text) == cpus


@pytest.mark.parametrize("bad", ["", "a", "1,", "3-1", "-2", "1-", "0 1"])
def test_a_bad_cpu_list_is_refused_naming_it(bad):
    with pytest.raises(ValueError, match="CPU list"):
        cpu_pin.parse_cpu_list(bad)


def test_the_plan_takes_the_last_cpu_and_leaves_the_others_to_the_rest():
    assert cpu_pin.plan("auto", {0, 1, 2, 3}) == (3, {0, 1, 2})
    assert cpu_pin.plan("1", {0, 1, 2}) == (1, {0, 2})
    assert cpu_pin.plan("auto", {4}) == "one CPU (4), nothing to set apart"


@pytest.mark.parametrize(("choice", "allowed", "why"), [
    ("5", {0, 1}, r"CPU 5 is not one this process may run on \(0-1\)"),
    ("0", {0}, "the only one this process may run on"),
    ("-1", {0, 1}, "expected 'auto' or a CPU number"),
    ("first", {0, 1}, "expected 'auto' or a CPU number"),
])
def test_a_cpu_the_loop_cannot_have_is_refused_naming_why(choice, allowed, why):
    with pytest.raises(ValueError, match=why):
        cpu_pin.plan(choice, allowed)


def test_the_plan_command_prints_the_loop_cpu_and_the_rest_or_why_not():
    done = pin_cli("plan", "auto")
    assert done.returncode == 0, done.stderr
    if len(ALLOWED) < 2:
        assert done.stdout.startswith("off: one CPU")
    else:
        assert done.stdout.split() == [str(max(ALLOWED)), cpu_pin.cpu_list(ALLOWED - {max(ALLOWED)})]
    refused = pin_cli("plan", str(max(ALLOWED) + 1))
    assert refused.returncode == 2 and "is not one this process may run on" in refused.stderr
    assert pin_cli("plan").returncode == 2 and "usage:" in pin_cli("plan").stderr


def test_run_starts_the_command_on_the_cpus_given():
    cpu = min(ALLOWED)
    done = pin_cli("run", str(cpu), "--", sys.executable, "-c",
                   "import os; print(sorted(os.sched_getaffinity(0)))")
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == f"[{cpu}]"


@pytest.mark.parametrize(("args", "code", "why"), [
    (["run", "x", "--", "true"], 2, "CPUS 'x'"),
    (["run", str(max(ALLOWED) + 64), "--", "true"], 2, "CPUS"),
    (["run", "0", "--", "no-such-program-here"], 127, "cannot run 'no-such-program-here'"),
    (["run", "0", "true"], 2, "usage:"),
])
def test_run_refuses_bad_cpus_or_a_missing_command(args, code, why):
    done = pin_cli(*args)
    assert done.returncode == code and why in done.stderr, done.stderr


def test_every_thread_of_a_process_moves_with_pin_every_thread():
    script = ("import os, threading\n"
              "from stack_common import cpu_pin\n"
              "ev = threading.Event(); t = threading.Thread(target=ev.wait); t.start()\n"
              f"cpu_pin.pin_every_thread({{{min(ALLOWED)}}})\n"
              "tasks = [int(x) for x in os.listdir('/proc/self/task')]\n"
              "print(sorted({tuple(sorted(os.sched_getaffinity(x))) for x in tasks}))\n"
              "ev.set(); t.join()\n")
    done = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True,
                          timeout=30)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == f"[({min(ALLOWED)},)]"


@pytest.mark.parametrize(("value", "why"), [
    ("x", "--loop-cpu must be a CPU number, got 'x'"),
    (str(max(ALLOWED) + 1), "is not one this process may run on"),
])
def test_control_loop_refuses_a_bad_loop_cpu_with_exit_2(value, why, capsys):
    with pytest.raises(SystemExit) as stop:
        parse_options(["--plant", "hardware", "--loop-cpu", value])
    assert stop.value.code == 2 and why in capsys.readouterr().err


@TWO_CPUS
def test_control_loop_splits_the_cpus_it_may_run_on():
    options = parse_options(["--plant", "hardware", "--loop-cpu", str(min(ALLOWED))])
    assert options.loop_cpu == min(ALLOWED) and options.rest_cpus == ALLOWED - {min(ALLOWED)}
    assert parse_options([]).rest_cpus is None


@pytest.mark.parametrize(("args", "why"), [
    (["--plant", "hardware", "--loop-cpu", "x"], "--loop-cpu x: expected 'auto' or a CPU number"),
    (["--plant", "hardware", "--loop-cpu", "4096"],
     "--loop-cpu 4096: CPU 4096 is not one this process may run on"),
    (["--plant", "hardware", "--topology", "distributed", "--loop-cpu", "0"],
     "--topology distributed has none"),
    (["--loop-cpu"], "--loop-cpu needs a value"),
])
def test_launch_refuses_a_bad_loop_cpu_before_anything_starts(args, why, tmp_path):
    launch = ["bash", str(ROOT / "ros2_ws" / "launch.sh"), *args, "--bag", str(tmp_path / "bag")]
    done = subprocess.run(launch, cwd=ROOT, capture_output=True, text=True, timeout=60,
                          env={**os.environ, "TMPDIR": str(tmp_path)})
    assert done.returncode == 2 and why in done.stderr, done.stderr
    assert not (tmp_path / "bag").exists()
    assert not list(tmp_path.glob("prosthesis_launch.*")), "a run directory was made"
