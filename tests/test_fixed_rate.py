"""The one fixed-rate loop (stack_common.fixed_rate) on a fake clock: deadlines, the three
overrun policies, and missed periods counted exactly, long stalls included."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from stack_common.fixed_rate import CATCH_UP, SKIP, FixedRateLoop, Overrun
from tests.fake_clock import FakeClock

MS = 1_000_000


def loop_on(clock: FakeClock, overrun=CATCH_UP, rate_hz=1000.0) -> FixedRateLoop:
    loop = FixedRateLoop(rate_hz, overrun, clock_ns=clock, sleep=clock.sleep)
    loop.start()
    return loop


def test_on_time_ticks_sleep_to_each_deadline_and_miss_nothing():
    clock = FakeClock(5 * MS)
    loop = loop_on(clock)
    ticks = [loop.next() for _ in range(5)]
    assert [t.index for t in ticks] == [0, 1, 2, 3, 4]
    assert [t.deadline_ns for t in ticks] == [5 * MS + i * MS for i in range(5)]
    assert all(t.start_ns == t.deadline_ns and not t.late and t.skipped == 0 for t in ticks)
    assert loop.missed_periods == 0 and loop.ticks == 5


def test_work_within_the_period_keeps_the_schedule():
    clock = FakeClock()
    loop = loop_on(clock)
    for _ in range(10):
        tick = loop.next()
        clock.advance(0.0007)  # 0.7 ms of work in a 1 ms period
    assert tick.index == 9 and tick.deadline_ns == 9 * MS and loop.missed_periods == 0


def test_catch_up_runs_every_late_deadline_back_to_back():
    clock = FakeClock()
    loop = loop_on(clock, CATCH_UP)
    loop.next()
    clock.advance(0.0035)  # a 3.5 ms stall after tick 0
    ticks = [loop.next() for _ in range(5)]
    assert [t.index for t in ticks] == [1, 2, 3, 4, 5]
    assert [t.late for t in ticks] == [True, True, False, False, False]
    # Tick 1 is due at 1 ms and starts at 3.5 ms; 2 at 3.5 (1.5 late); 3 at 3.5 (0.5 late); 4 on time.
    assert [t.start_ns for t in ticks[:3]] == [3_500_000] * 3
    assert ticks[3].start_ns == ticks[3].deadline_ns == 4 * MS
    assert loop.missed_periods == 2 and loop.skipped_periods == 0


def test_skip_serves_the_latest_passed_deadline_on_its_phase():
    clock = FakeClock()
    loop = loop_on(clock, SKIP)
    loop.next()
    clock.advance(0.0035)
    tick = loop.next()
    assert tick.index == 3 and tick.deadline_ns == 3 * MS and tick.skipped == 2 and not tick.late
    assert tick.lateness_ns == 500_000 and tick.wake_lateness_ns == 2_500_000
    assert loop.next().index == 4 and loop.missed_periods == 2


def test_catch_up_limit_catches_up_short_stalls_and_skips_long_ones():
    clock = FakeClock()
    loop = loop_on(clock, Overrun(catch_up_limit=50))
    loop.next()
    clock.advance(0.0201)  # 20 periods behind: caught up
    assert loop.next().index == 1
    for _ in range(30):
        loop.next()
    assert loop.skipped_periods == 0
    clock.advance(0.3)  # a 300 ms stall: skipped, each period counted
    tick = loop.next()
    assert tick.skipped >= 299 and loop.skipped_periods == tick.skipped
    assert loop.max_lateness_ns >= 300 * MS - MS


@pytest.mark.parametrize("overrun", [CATCH_UP, SKIP, Overrun(catch_up_limit=50)])
def test_a_stall_costs_the_same_missed_periods_under_every_policy(overrun):
    """300 ms lost at 1 kHz: 300 missed periods, whether run late or skipped."""
    clock = FakeClock()
    loop = loop_on(clock, overrun)
    loop.next()
    clock.advance(0.3015)  # tick 1 (due at 1 ms) starts at 301.5 ms: deadlines 1..300 missed
    while loop.next().index < 400:
        pass
    assert loop.missed_periods == 300


@given(stalls=st.lists(st.tuples(st.integers(0, 500), st.integers(0, 30_000_000)), min_size=1, max_size=8),
       limit=st.sampled_from([None, 0, 1, 50]))
def test_missed_periods_are_the_deadlines_not_started_within_a_period(stalls, limit):
    """Whatever the stalls and the policy: every deadline up to the last tick is either served
    within its period or counted missed, exactly once."""
    clock = FakeClock()
    loop = loop_on(clock, Overrun(catch_up_limit=limit))
    served_on_time = 0
    last = -1
    for ticks_before, stall_ns in stalls:
        for _ in range(ticks_before):
            tick = loop.next()
            served_on_time += not tick.late
            last = tick.index
        clock.now_ns += stall_ns
    tick = loop.next()
    served_on_time += not tick.late
    last = tick.index
    assert loop.missed_periods == (last + 1) - served_on_time


@pytest.mark.parametrize("overrun", [CATCH_UP, SKIP, Overrun(catch_up_limit=50)])
def test_a_stall_is_one_event_however_many_periods_under_every_policy(overrun):
    clock = FakeClock()
    loop = loop_on(clock, overrun)
    loop.next()
    clock.advance(0.0515)  # tick 1 is due at 1 ms: 50 periods behind at the next wake-up
    first = loop.next()
    assert first.stall and first.behind == 50
    while loop.next().index < 100:  # caught up (or skipped): on schedule again
        pass
    assert loop.stalls == 1
    clock.stall_next_sleep_s = 0.0031  # a second stall, by oversleeping
    tick = loop.next()
    assert tick.stall and tick.behind == 3 and loop.stalls == 2
    assert loop.stats()["stalls"] == 2


def test_a_late_tick_within_its_period_is_no_stall():
    clock = FakeClock()
    loop = loop_on(clock, SKIP)
    loop.next()
    clock.advance(0.0019)  # due at 1 ms, wakes at 1.9 ms: late, but within its period
    tick = loop.next()
    assert not tick.stall and tick.behind == 0 and loop.stalls == 0 and loop.missed_periods == 0


@given(stalls=st.lists(st.tuples(st.integers(1, 500), st.integers(0, 30_000_000)), min_size=1, max_size=8),
       limit=st.sampled_from([None, 0, 1, 50]))
def test_stalls_are_the_falls_from_schedule(stalls, limit):
    """Whatever the policy: a stall is counted each time a tick finds the loop, on schedule
    until then, a period or more behind; a stall of under a period is none."""
    clock = FakeClock()
    loop = loop_on(clock, Overrun(catch_up_limit=limit))
    expected = 0
    for ticks_before, stall_ns in stalls:
        for _ in range(ticks_before):
            tick = loop.next()
        on_schedule = tick.start_ns - tick.deadline_ns < MS
        clock.now_ns += stall_ns
        due_ns = tick.deadline_ns + MS  # the deadline after the last tick's
        behind = max(0, (clock.now_ns - due_ns) // MS)
        tick = loop.next()
        assert tick.behind == behind
        assert tick.stall == (on_schedule and behind >= 1)
        expected += tick.stall
    assert loop.stalls == expected


def test_the_worst_wake_up_is_kept():
    clock = FakeClock()
    loop = loop_on(clock, SKIP)
    loop.next()
    clock.stall_next_sleep_s = 0.0123  # the sleep to deadline 1 oversleeps
    loop.next()
    assert loop.max_lateness_ns == 12_300_000 and loop.missed_periods == 12


@pytest.mark.parametrize("rate", [0, -1.0, float("nan"), float("inf"), True, "1000"])
def test_a_bad_rate_is_refused_naming_it(rate):
    with pytest.raises(ValueError, match="rate_hz"):
        FixedRateLoop(rate)


@pytest.mark.parametrize("limit", [-1, 1.5, True])
def test_a_bad_catch_up_limit_is_refused_naming_it(limit):
    with pytest.raises(ValueError, match="catch_up_limit"):
        Overrun(catch_up_limit=limit)
