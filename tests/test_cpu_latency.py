"""stack_common.cpu_latency: the /dev/cpu_dma_latency request, its holder process, and
launch.sh --cpu-latency (held for the run, released after it, refused = a warning).
ROS domain ids 40–41 are this file's.

The device reports the lowest request of every process on the machine, so a release is
checked as the kernel defines it: no file of ours has the device open any more (another
process's request, e.g. a realtime run's, may hold the value down meanwhile)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from stack_common import cpu_latency

ROOT = Path(__file__).resolve().parent.parent
LAUNCH = ROOT / "ros2_ws" / "launch.sh"
writable = pytest.mark.skipif(not os.access(cpu_latency.DEVICE, os.W_OK),
                              reason=f"{cpu_latency.DEVICE} is not writable here (needs root)")


@writable
def test_the_request_holds_while_open_and_ends_when_closed():
    before = cpu_latency.current()
    with cpu_latency.held(0):
        assert cpu_latency.current() == 0
        assert os.getpid() in device_holders()
    assert released(before, lambda pid, _env: pid == os.getpid())


@pytest.mark.parametrize("value", [-1, 2_000_000_001, 1.5, True, "0"])
def test_a_bad_latency_is_refused_naming_it(value):
    with pytest.raises(ValueError, match="microseconds"):
        cpu_latency.hold(value)


def test_a_device_that_cannot_be_opened_is_refused_naming_it(tmp_path):
    missing = tmp_path / "no_such_device"
    with pytest.raises(cpu_latency.CpuLatencyRefused, match="no_such_device"):
        cpu_latency.hold(0, str(missing))
    with cpu_latency.held(None, str(missing)):  # None: nothing requested, nothing opened
        pass


def test_a_commands_refused_latency_exits_1_saying_why_before_the_work(tmp_path, capsys):
    missing = str(tmp_path / "no_such_device")
    done = []
    with pytest.raises(SystemExit) as exit_:
        cpu_latency.held_or_exit(0, lambda: done.append(1), "bench", missing)
    assert exit_.value.code == 1 and not done
    err = capsys.readouterr().err
    assert err.startswith("bench: cannot open ") and "no_such_device" in err and err.count("\n") == 1
    assert cpu_latency.held_or_exit(None, lambda: 42, "bench", missing) == 42  # None: nothing held


def device_holders() -> dict[int, bytes]:
    """{pid: environ} of the processes with /dev/cpu_dma_latency open (each holds a request)."""
    found = {}
    for entry in Path("/proc").iterdir():
        try:
            if any(os.readlink(fd) == cpu_latency.DEVICE for fd in (entry / "fd").iterdir()):
                found[int(entry.name)] = (entry / "environ").read_bytes()
        except (OSError, ValueError):
            continue
    return found


def released(before: int, ours) -> bool:
    """None of our requests is open; with no other request, the device reads as before."""
    holders = device_holders()
    if any(ours(pid, environ) for pid, environ in holders.items()):
        return False
    return bool(holders) or cpu_latency.current() == before


def holder(*args):
    return subprocess.Popen([sys.executable, "-m", "stack_common.cpu_latency", *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@writable
def test_the_holder_process_holds_until_sigterm():
    before = cpu_latency.current()
    proc = holder("0")
    try:
        assert "holding" in proc.stdout.readline()
        assert cpu_latency.current() == 0
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert released(before, lambda pid, _env: pid == proc.pid)


def test_the_holder_exits_1_with_the_reason_when_refused(tmp_path):
    proc = holder("0", "--device", str(tmp_path / "nope"))
    _, stderr = proc.communicate(timeout=30)
    assert proc.returncode == 1 and "nope" in stderr


def launch(tmp_path, domain_id, **env):
    return subprocess.run(["bash", str(LAUNCH), "--duration", "0.3", "--domain-id", str(domain_id),
                           "--bag", str(tmp_path / "bag"), "--cpu-latency", "0"],
                          capture_output=True, text=True, timeout=180, cwd=ROOT,
                          env={**os.environ, "PYTHON": sys.executable, **env})


def custom_data(bag: Path) -> dict:
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    return meta["custom_data"]


@writable
@pytest.mark.processes
def test_launch_holds_the_latency_for_the_run_and_releases_it(tmp_path):
    before = cpu_latency.current()
    mark = f"CPU_LATENCY_TEST_RUN={tmp_path}"  # inherited by the launch's holder process
    out = launch(tmp_path, 40, CPU_LATENCY_TEST_RUN=str(tmp_path))
    assert out.returncode == 0, out.stdout + out.stderr
    assert "held at 0 us for the run" in out.stdout
    assert custom_data(tmp_path / "bag")["cpu_latency_us"] == "0"
    def ours(_pid, environ):
        return mark.encode() in environ.split(b"\0")
    deadline = time.monotonic() + 5  # the holder has exited with the launch
    while not released(before, ours) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert released(before, ours)


@pytest.mark.processes
def test_launch_warns_and_runs_on_when_the_request_is_refused(tmp_path):
    out = launch(tmp_path, 41, CPU_LATENCY_DEVICE=str(tmp_path / "nope"))
    assert out.returncode == 0, out.stdout + out.stderr
    assert "real-time settings not applied" in out.stderr and "--cpu-latency 0 (" in out.stderr
    assert "nope" in out.stderr
    data = custom_data(tmp_path / "bag")
    assert "cpu_latency_us" not in data and data["rt_refused"] == "cpu_latency_us 0"
