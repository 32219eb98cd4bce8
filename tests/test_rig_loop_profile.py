"""hardware_bridge.profile: the composed bridge's stage stamps per sample (pure parts, the
kernel's receive stamp on a real socket, the table's command line)."""

from __future__ import annotations

import itertools
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from hardware_bridge.held_io import HeldGilSocket
from hardware_bridge.profile import (
    ANSWERED,
    ARRIVED,
    CHECKED,
    POINTS,
    SENT,
    UNSET,
    WOKE,
    RigLoopProfile,
    StampedBeat,
    WorkLog,
    late_wakes,
    off_cpu_causes,
    stage_table,
    thread_switches,
    window_table,
    work_table,
)
from stack_common.handover import NO_BEAT, in_pieces


def profile_with_clock(n: int) -> RigLoopProfile:
    ticks = itertools.count(1_000_000, 10)  # after every datagram's arrival here
    return RigLoopProfile(n, clock_ns=lambda: next(ticks))


def answer(profile: RigLoopProfile, k: int, arrived: int, woke: int) -> None:
    profile.datagram(arrived, woke)
    for point in (CHECKED, ANSWERED, SENT):
        profile.mark(point)
    profile.answered(k)


def test_a_row_is_kept_once_per_answered_sample_and_only_then():
    profile = profile_with_clock(4)
    answer(profile, 0, 900, 950)
    first = profile.rows[0].copy()
    answer(profile, 0, 2000, 2050)  # sample 0 asked again: its first answer's stamps stay
    np.testing.assert_array_equal(profile.rows[0], first)
    profile.datagram(3000, 3050)  # a datagram that is no answered state (a hello, a reject)
    profile.mark(CHECKED)
    assert np.all(profile.rows[1:] == UNSET)
    answer(profile, 2, 4000, 4005)
    assert np.all(profile.rows[2] != UNSET) and np.all(np.diff(profile.rows[2]) >= 0)
    answer(profile, 9, 5000, 5005)  # beyond the trial's samples: ignored
    profile.rig_round_trip(None, 123)  # a command the bridge does not know
    profile.rig_round_trip(2, 456)
    assert list(profile.round_trip_ns) == [UNSET, UNSET, 456, UNSET]


def test_a_datagram_arriving_after_the_one_before_was_done_is_turned_to_as_it_arrives():
    """Read in the same wake as another, a datagram's turn is the end of that one's, or its
    own arrival if it queued later: its wait is never negative."""
    profile = profile_with_clock(3)
    answer(profile, 1, 900, 950)  # queued while the thread was busy: its turn is the stamp given
    answer(profile, 2, 990, 960)  # queued after the one before was done, read in the same wake
    assert profile.rows[1, WOKE] == 950 and profile.rows[2, WOKE] == profile.rows[2, ARRIVED] == 990
    assert np.all(np.diff(profile.rows[1:], axis=1) >= 0)


def test_the_table_leaves_sample_0_out_and_names_each_stage():
    profile = profile_with_clock(3)
    for k in range(3):
        answer(profile, k, 10 + k, 20 + k)
        profile.rig_round_trip(k, 50_000)
    table = {name: (n, p50) for name, n, p50, _, _ in stage_table(profile.rows, profile.round_trip_ns)}
    assert all(n == 2 for n, _ in table.values())  # samples 1 and 2
    assert table["rig: state sent → command received (round trip)"][1] == 50.0
    profile.round_trip_ns[2] = UNSET  # the rig timed sample 1's command only
    timed = stage_table(profile.rows, profile.round_trip_ns, timed_only=True)
    assert all(n == 1 for _, n, _, _, _ in timed)


def test_the_kernel_stamps_each_datagram_as_it_queues_it():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        rx.bind(("127.0.0.1", 0))
        rx.setblocking(False)
        io = HeldGilSocket(rx, ("127.0.0.1", 9))
        io.stamp_arrivals()
        time.sleep(0.1)  # (the kernel turns its stamps on shortly after)
        before = time.monotonic_ns()
        tx.sendto(b"state", rx.getsockname())
        time.sleep(0.05)
        data, _ = io.recvfrom()
        after = time.monotonic_ns()
        stamp = io.last_arrival_ns()
    assert data == b"state"
    assert before <= stamp <= before + (after - before) // 2  # queued at once, read 50 ms later


def test_the_table_command_refuses_a_file_that_is_not_a_profile(tmp_path):
    other = tmp_path / "other.npz"
    np.savez(other, ticks=np.zeros((2, 6)))
    for path in (other, tmp_path / "missing.npz"):
        r = subprocess.run([sys.executable, "-m", "hardware_bridge.profile", str(path)],
                           capture_output=True, text=True)
        assert r.returncode == 2 and "not a rig loop profile" in r.stderr and "Traceback" not in r.stderr
    good = tmp_path / "good.npz"
    profile = profile_with_clock(2)
    answer(profile, 1, 10, 20)
    profile.work["executor"].run(sorted, [2, 1])
    profile.save(good)
    r = subprocess.run([sys.executable, "-m", "hardware_bridge.profile", str(good)],
                       capture_output=True, text=True)
    assert r.returncode == 0 and all(name in r.stdout for name in ("controller's answer", "recvfrom"))
    assert "after their arrival: 0 of 1; arrived during the executor's timed work 0.0 %" in r.stdout
    assert "the executor's timed work: start → end; CPU" in r.stdout and "  sorted " in r.stdout
    assert "off the CPU > 1 ms: 0 pieces; preempted 0, waited (not preempted) 0, neither 0" in r.stdout
    assert len(POINTS) == 7


def test_a_threads_work_is_stamped_from_its_start_to_its_end_up_to_its_capacity():
    ticks = itertools.count(100, 10)
    log = WorkLog(2, clock_ns=lambda: next(ticks))
    assert log.run(lambda a, b: a + b, 1, 2) == 3
    beat = StampedBeat(NO_BEAT, log)  # the work after the beat's wait, stamped
    assert beat.after_next(lambda: "diagnostics") == "diagnostics"
    log.run(lambda: None)  # beyond the capacity: run, not kept
    np.testing.assert_array_equal(log.kept(), [[100, 110], [120, 130]])
    assert [log.names[i] for i in log.kinds[:log.count]] == [
        "test_a_threads_work_is_stamped_from_its_start_to_its_end_up_to_its_capacity.<locals>.<lambda>"] * 2


def _report():
    yield
    yield


def test_the_pieces_of_a_job_are_named_after_the_job_and_tabled_by_kind():
    ticks, cpu = itertools.count(0, 1_000), itertools.count(0, 500)
    log = WorkLog(8, clock_ns=lambda: next(ticks), cpu_ns=lambda: next(cpu))
    in_pieces(StampedBeat(NO_BEAT, log), _report())  # two pieces and the end: three runs of next
    log.run(sorted, [2, 1])
    assert log.names == ["_report", "sorted"]
    table = work_table(log.kept(), log.kinds[:log.count], log.cpu[:log.count], log.names)
    assert table == [("_report", 3, 1.0, 1.0, 1.0, 0.5, 0.5), ("sorted", 1, 1.0, 1.0, 1.0, 0.5, 0.5)]


def test_a_piece_off_its_cpu_is_told_preempted_waited_or_neither_by_its_context_switches():
    """Four pieces of 2 ms wall time each, 0.1 ms of CPU: one preempted (an involuntary
    switch), one that waited (a voluntary one only), one with no switch at all (its virtual
    CPU stopped), and one of 1.5 ms with 1 ms of CPU (off its CPU 0.5 ms: not counted)."""
    ticks = iter([0, 2_000_000, 10_000_000, 12_000_000, 20_000_000, 22_000_000, 30_000_000, 31_500_000])
    cpu = iter([0, 100_000, 0, 100_000, 0, 100_000, 0, 1_000_000])
    switches = iter([(0, 0), (0, 1), (0, 1), (3, 1), (3, 1), (3, 1), (3, 1), (4, 1)])
    log = WorkLog(4, clock_ns=lambda: next(ticks), cpu_ns=lambda: next(cpu), switches=lambda: next(switches))
    for _ in range(4):
        log.run(lambda: None)
    np.testing.assert_array_equal(log.switches, [[0, 1], [3, 0], [0, 0], [1, 0]])
    assert off_cpu_causes(log.kept(), log.cpu, log.switches) == {
        "pieces": 3, "preempted": 1, "waited": 1, "unswitched": 1}
    voluntary, involuntary = thread_switches()  # this thread's own, from the kernel
    time.sleep(0.002)  # a sleep is a voluntary switch
    assert thread_switches()[0] > voluntary and thread_switches()[1] >= involuntary


def test_a_late_read_state_is_put_down_to_the_work_it_arrived_during():
    profile = profile_with_clock(5)
    answer(profile, 0, 0, 10)  # sample 0: left out
    answer(profile, 1, 1_000, 200_000)  # 199 µs late, during the executor's work
    answer(profile, 2, 2_000, 2_050)  # on time, during an observer's item: not counted
    answer(profile, 3, 300_000, 450_000)  # 150 µs late, during nothing stamped
    answer(profile, 4, 500_000, 700_000)  # late, during both
    work = {"executor": np.array([[500, 1_500], [499_000, 501_000]]),
            "observers": np.array([[1_900, 2_100], [499_500, 500_500]])}
    w = late_wakes(profile.rows, work)
    assert w == {"samples": 4, "late": 3, "during": {"executor": 2, "observers": 1}, "none": 1}
    assert late_wakes(profile.rows, {"executor": np.empty((0, 2), dtype=np.int64)})["none"] == 3


def test_the_run_in_windows_shows_where_the_loops_own_work_cost_more():
    """Two seconds of samples, the second with every stage twice as long and one late wake:
    each window's p50s are its own, the round trip's too; a bad window length exits 2."""
    rows = np.full((2001, len(POINTS)), UNSET, dtype=np.int64)
    trips = np.full(2001, UNSET, dtype=np.int64)
    for k in range(2001):
        slow = 2 if k > 1000 else 1
        arrived = k * 1_000_000
        rows[k] = [arrived + i * 10_000 * slow for i in range(len(POINTS))]
        trips[k] = 100_000 * slow
    rows[1500, 1:] += 200_000  # turned to 200 µs after its arrival
    table = window_table(rows, trips, 1.0)
    assert [(start, n) for start, n, *_ in table] == [(0.0, 1000), (1.0, 1000)]  # sample 0 left out
    first, second = table
    assert first[2] == 0.0 and second[2] == pytest.approx(0.1)
    assert first[3:7] == (10.0, 10.0, 10.0, 10.0) and second[3:7] == (20.0, 20.0, 20.0, 20.0)
    assert first[7:] == (100.0, 100.0) and second[7:] == (200.0, 200.0)
    trips[1:1500] = UNSET  # the rig timed only the later commands
    assert [(start, n) for start, n, *_ in window_table(rows, trips, 1.0, timed_only=True)] == [(0.0, 501)]
    assert window_table(np.full((3, len(POINTS)), UNSET), np.full(3, UNSET), 1.0) == []


def test_the_windows_flag_prints_the_run_and_refuses_a_bad_length(tmp_path):
    good = tmp_path / "good.npz"
    profile = profile_with_clock(3)
    for k in range(3):
        answer(profile, k, 10 + k, 20 + k)
    profile.save(good)
    r = subprocess.run([sys.executable, "-m", "hardware_bridge.profile", str(good), "--windows", "0.5"],
                       capture_output=True, text=True)
    assert r.returncode == 0 and "per 0.5 s of the run" in r.stdout, r.stderr
    assert r.stdout.rstrip().splitlines()[-1].split()[:2] == ["0.0", "2"]
    for bad in ("0", "-1", "nan", "x"):
        r = subprocess.run([sys.executable, "-m", "hardware_bridge.profile", str(good), "--windows", bad],
                           capture_output=True, text=True)
        assert r.returncode == 2 and "--windows" in r.stderr and "Traceback" not in r.stderr
