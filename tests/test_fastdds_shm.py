"""The shared-memory files a killed process left: found, removed, and no longer a hang.

A zero-byte ``fastrtps_port<N>`` (a port whose creator was killed before it initialised it)
hangs the next participant that draws port N in its first ``Node()``. Domain 97 is this
file's: its participant 0 takes port 7400 + 250·97 + 11.
"""

from __future__ import annotations

import mmap
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from stack_common.fastdds_shm import MIN_AGE_S, SHM_DIR, remove_stale, stale_files

ROOT = Path(__file__).resolve().parent.parent
DOMAIN = 97
PORT = 7400 + 250 * DOMAIN + 11  # the user-traffic port of the domain's participant 0
HOLD = ("import mmap, os, sys, time\n"
        "fd = os.open(sys.argv[1], os.O_RDWR)\n"
        "if sys.argv[2] == 'map':\n"
        "    m = mmap.mmap(fd, 4096); os.close(fd)\n"
        "print('held', flush=True); time.sleep(60)\n")


def old(*paths: Path) -> None:
    then = time.time() - 10 * MIN_AGE_S
    for path in paths:
        os.utime(path, (then, then))


def make(directory: Path, *names: str, size: int = 0) -> list[Path]:
    paths = []
    for name in names:
        path = directory / name
        path.write_bytes(b"\0" * size)
        paths.append(path)
    old(*paths)
    return paths


def holder(path: Path, how: str) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(path), how], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline() == "held\n"
    return proc


def test_a_dead_ports_files_are_stale_and_nothing_else_is(tmp_path):
    dead = make(tmp_path, "fastrtps_port47665", "fastrtps_port47665_el", "sem.fastrtps_port47665_mutex")
    segment = make(tmp_path, "fastrtps_1994bc6104727d39", "fastrtps_1994bc6104727d39_el")
    others = make(tmp_path, "lttng-ust-wait-6", "fastrtps_notes.txt", "sem.other_mutex")
    assert sorted(stale_files(tmp_path)) == sorted(dead + segment)
    assert sorted(remove_stale(tmp_path)) == sorted(dead + segment)
    assert sorted(tmp_path.iterdir()) == sorted(others)


@pytest.mark.parametrize("how", ["open", "map"])
def test_a_port_a_process_holds_stays_with_its_lock_and_semaphore(tmp_path, how):
    """Held open (as a participant holds its lock file) or mapped (as it maps its port after
    closing the descriptor): the whole group stays."""
    names = ("fastrtps_port7000", "fastrtps_port7000_el", "sem.fastrtps_port7000_mutex")
    port, lock, sem = make(tmp_path, *names, size=mmap.PAGESIZE)
    proc = holder(lock if how == "open" else port, how)
    try:
        assert stale_files(tmp_path) == []
    finally:
        proc.kill()
        proc.wait()
    assert sorted(stale_files(tmp_path)) == sorted([port, lock, sem])


def test_files_younger_than_the_guard_stay(tmp_path):
    (port,) = make(tmp_path, "fastrtps_port19661")
    port.touch()  # just made: a participant in another PID namespace may be creating it
    assert stale_files(tmp_path) == []
    assert stale_files(tmp_path, now=time.time() + 2 * MIN_AGE_S) == [port]


def test_the_command_lists_then_removes(tmp_path):
    (port,) = make(tmp_path, "fastrtps_port19661")
    cmd = [sys.executable, "-m", "stack_common.fastdds_shm", "--dir", str(tmp_path)]
    listed = subprocess.run([*cmd, "--dry-run"], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert listed.returncode == 0 and listed.stdout.split() == [str(port)] and port.exists()
    removed = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert removed.returncode == 0 and "1 removed" in removed.stderr and not port.exists()
    assert subprocess.run([*cmd, "--no-such-flag"], capture_output=True, cwd=ROOT, timeout=60).returncode == 2


@pytest.fixture
def dead_port():
    """A zero-byte port file where the domain's participant 0 puts its port (as a process
    killed while creating it leaves it)."""
    path = SHM_DIR / f"fastrtps_port{PORT}"
    if path.exists():
        pytest.skip(f"{path} exists: a participant on domain {DOMAIN} is running")
    path.touch()
    old(path)
    yield path
    path.unlink(missing_ok=True)


NODE = ("import rclpy, sys\nfrom rclpy.node import Node\n"
        "from stack_common.node_main import join_ros\n"
        "(join_ros() if sys.argv[1] == 'stack' else rclpy.init())\n"
        "Node('joined'); print('joined', flush=True); rclpy.shutdown()\n")


def join(how: str, timeout_s: float = 60) -> subprocess.CompletedProcess:
    env = dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    return subprocess.run([sys.executable, "-c", NODE, how], capture_output=True, text=True, cwd=ROOT,
                          env=env, timeout=timeout_s)


def test_a_plain_participant_hangs_on_a_dead_port(dead_port):
    """What the stack's nodes are protected from: rclpy alone waits on the file forever."""
    with pytest.raises(subprocess.TimeoutExpired):
        join("plain", timeout_s=8)


def test_a_node_of_the_stack_removes_the_dead_port_and_joins(dead_port):
    out = join("stack")
    assert out.returncode == 0 and out.stdout == "joined\n", out.stderr
    assert f"fastrtps_port{PORT}" in out.stderr and "stale Fast DDS shared-memory" in out.stderr
