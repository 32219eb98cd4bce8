"""benchmarks/bench_bridge.py's reading of a trial, without processes: the rig's record
(stops, stalls, flags, Table II), a stop classified as the rig's or the stack's, the summary's
targets, and the memory growth of a soak."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.bench_bridge import (
    NOT_RUN,
    PRECEDES_S,
    RIG_STOP,
    STACK_STOP,
    WALKED,
    BridgeLimits,
    bag_check,
    classify_stop,
    deviation_percent,
    rig_events,
    rig_table,
    rss_growth,
    stack_stall_run,
    stop_time,
    summarise,
)
from hardware_bridge import protocol
from prosthesis_core.controller import PAPER_GAINS, ControllerGains
from prosthesis_core.gait import load_gait
from tests.test_recorder_summary import write_bag

RATE = 1000.0
PERIOD_NS = 1_000_000


def record_of(steps, clock_ns, faults, x=None) -> dict:
    """A rig record as the emulator's --record writes it; the leg on the gait unless ``x``."""
    steps = np.asarray(steps)
    gait = load_gait()
    if x is None:  # the held rows (before the first running one) are sample 0's posture
        start = int(np.flatnonzero((np.asarray(faults) & protocol.RIG_HELD) == 0)[0]) - 1
        x = np.array([gait.sample(max(s - steps[start], 0) / RATE)[:6] for s in steps])
    return {"step": steps, "rig_time_ns": np.asarray(clock_ns, dtype=np.int64), "faults": np.asarray(faults),
            "x": np.asarray(x, dtype=float), "effort": np.zeros((len(steps), 3))}


def test_a_leg_on_its_gait_has_a_tiny_table_ii_and_the_trial_ends_at_n_samples():
    held, n = 5, 200
    steps = np.arange(held + n + 50)
    faults = np.where(steps < held, protocol.RIG_HELD, 0)
    t = rig_table(record_of(steps, steps * PERIOD_NS, faults), RATE, n_samples=n)
    assert t["samples"] == n  # samples 0..n-1, each with its effort span of one period
    assert t["limit_at_s"] is None and t["end_stop_at_s"] is None
    assert t["rig_stalls"] == [] and t["rig_flags"] == {}
    assert max(t["RMSE"][:3]) < 1e-12  # x is the gait itself


def test_a_stall_caught_up_or_frozen_over_is_found_on_the_rigs_clock_and_the_table_ends_at_the_limit():
    held = 3
    steps = list(range(held + 100))
    clock = [s * PERIOD_NS for s in steps]
    # catch-up: 25 periods late, the step jumps by 25 with the clock
    steps += [s + 24 for s in range(held + 100, held + 200)]
    clock += [s * PERIOD_NS for s in steps[held + 100:]]
    # freeze: 30 ms on the clock, the step goes on by one
    steps += [s + 1 for s in range(steps[-1], steps[-1] + 100)]
    clock += [clock[-1] + 30 * PERIOD_NS + i * PERIOD_NS for i in range(100)]
    steps, clock = np.array(steps), np.array(clock)
    faults = np.where(np.arange(len(steps)) < held, protocol.RIG_HELD, 0)
    faults[held + 100] |= protocol.FAULT_OVERRUN
    rec = record_of(steps, clock, faults)
    out_row = held + 250
    rec["x"][out_row, 1] = 3.0  # the thigh past the bridge's 2.4 rad: it latches here
    t = rig_table(rec, RATE, n_samples=10_000)
    k = steps - steps[held - 1]
    assert t["limit_at_s"] == pytest.approx(k[out_row] / RATE)
    assert "thigh" in t["limit"]
    assert [(s["at_s"], round(s["ms"]), s["periods"]) for s in t["rig_stalls"]] == [
        (pytest.approx(k[held + 99] / RATE), 25, 25), (pytest.approx(k[held + 199] / RATE), 30, 1)]
    assert t["rig_flags"] == {"overrun": {"first_at_s": pytest.approx(k[held + 100] / RATE), "states": 1}}
    # every sample before the latch but the one whose effort spans the 25 missed periods
    assert t["samples"] == (out_row - (held - 1)) - 1


def test_the_commands_the_rig_held_are_counted_by_how_late_they_were():
    held, n = 2, 100
    steps = np.arange(held + n + 10)
    faults = np.where(steps < held, protocol.RIG_HELD, 0)
    rec = record_of(steps, steps * PERIOD_NS, faults)
    answers = steps - 1  # each period's command answered the state just before it: on time
    answers[:held + 1] = -1  # on the stand, and sample 0's period: ...
    answers[held] = held - 1  # ... its answer, on time
    # (sample s is step s + held - 1; the command over the period after it, row s + held)
    answers[held + 40:held + 45] = 39 + held - 1  # the answer to sample 39, held after samples 40..44
    answers[held + 70] = -1  # no command (the rig's watchdog): not counted here
    rec["cmd_answers_step"] = answers
    c = rig_table(rec, RATE, n_samples=n)["commands"]
    assert c == {"late_periods": 5, "worst_periods_late": 5, "worst_at_s": pytest.approx(44 / RATE)}
    on_time = record_of(steps, steps * PERIOD_NS, faults)
    on_time["cmd_answers_step"] = np.where(steps >= held, steps - 1, -1)
    assert rig_table(on_time, RATE, n_samples=n)["commands"] == {
        "late_periods": 0, "worst_periods_late": 0, "worst_at_s": None}
    assert rig_table(record_of(steps, steps * PERIOD_NS, faults), RATE, n_samples=n)["commands"] is None


def table_with_flag_from(flag: int, sample: int) -> dict:
    """60 samples after 2 on the stand, ``flag`` set from sample ``sample`` on."""
    held = 2
    steps = np.arange(held + 60)
    faults = np.where(steps < held, protocol.RIG_HELD, 0)
    faults[held + sample:] |= flag
    return rig_table(record_of(steps, steps * PERIOD_NS, faults), RATE, n_samples=1000)


def test_the_end_stop_ends_the_table_at_the_state_before_it():
    t = table_with_flag_from(protocol.FAULT_END_STOP, 40)
    assert t["end_stop_at_s"] == pytest.approx(40 / RATE)  # sample 40: k of the row before the flag
    assert t["samples"] == 40
    assert t["rig_flags"]["end_stop"]["states"] == 20


def test_a_trial_walked_only_with_every_step_no_latch_no_stop_and_exit_0():
    full = {"steps": 5000, "latched_fault": None, "end_reason": None}
    assert stop_time(0, full, {}, 5000, RATE) == (True, None)
    assert stop_time(1, {**full, "steps": 1200}, {}, 5000, RATE) == (False, 1.2)
    latched = {**full, "latched_fault": "knee at 2.1 outside [-0.2, 2]"}
    assert stop_time(1, latched, {"limit_at_s": 0.043}, 5000, RATE) == (False, 0.043)
    # the leg ran out of the limits before the bridge stopped early: the earlier one
    assert stop_time(1, {**latched, "steps": 900}, {"limit_at_s": 0.7}, 5000, RATE) == (False, 0.7)
    # failed with every step walked and no stop on record (e.g. the recorder): no stop time
    assert stop_time(1, full, {}, 5000, RATE) == (False, None)
    assert stop_time(0, {}, {}, 5000, RATE) == (False, None)  # no BRIDGE_SUMMARY at all


def test_a_stop_is_the_rigs_only_after_a_rig_stall_or_fault_just_before_it():
    assert classify_stop(True, None, [(1.0, "stall")]) == (WALKED, [])
    assert classify_stop(False, 2.0, [(1.5, "stall"), (2.5, "later")]) == (RIG_STOP, ["stall"])
    assert classify_stop(False, 2.0, [(2.5, "later")]) == (STACK_STOP, [])
    assert classify_stop(False, 2.0, []) == (STACK_STOP, [])
    assert classify_stop(False, 2.0, [(None, "a rig restart")]) == (RIG_STOP, ["a rig restart"])
    # long before the stop: the leg walked on after it, the stall did not stop it
    assert classify_stop(False, 30.0, [(30.0 - PRECEDES_S - 0.5, "stall")]) == (STACK_STOP, [])
    # a run that failed with no stop time: only a restart explains it
    assert classify_stop(False, None, [(9.0, "stall")]) == (STACK_STOP, [])


def test_rig_events_are_stalls_bad_packets_and_restarts_not_the_rigs_watchdog_or_end_stop():
    table = {"rig_stalls": [{"at_s": 1.0, "ms": 23.0, "periods": 23}],
             "rig_flags": {"watchdog": {"first_at_s": 0.5, "states": 3},
                           "overrun": {"first_at_s": 0.2, "states": 9},
                           "end_stop": {"first_at_s": 2.5, "states": 9},
                           "bad_packet": {"first_at_s": 2.0, "states": 1}}}
    events = rig_events(table, {"rig_restarts": 0})
    assert [at for at, _ in events] == [1.0, 2.0]
    assert rig_events({**table, "rig_stalls": []}, {"rig_restarts": 1})[-1][0] is None
    assert rig_events({}, {}) == []


def trial(outcome: str, p99_us: float | None = 200.0, worst_percent: float | None = None) -> dict:
    rt = {} if p99_us is None else {"p50": p99_us / 2, "p99": p99_us}
    return {"outcome": outcome, "table_ii_deviation_percent": None if worst_percent is None
            else {"worst": worst_percent},
            "rig": {"round_trip_us": rt, "missed_periods": 3, "missed_fraction": 0.001}}


def test_the_summary_passes_a_target_only_on_the_evidence_of_every_trial():
    good = [trial(WALKED, 250.0, 2.0), trial(RIG_STOP, 280.0), trial(WALKED, 150.0, 4.9)]
    s = summarise(good)
    assert s["targets"] == {"round_trip_p99": True, "walks": True, "table_ii": True}
    assert (s["walked"], s["stops_after_rig_stall_or_fault"], s["stops_unexplained"]) == (2, 1, 0)
    assert s["round_trip_p99_us"] == {"worst": 280.0, "median": 250.0}
    assert s["missed_periods"] == 9
    bad = summarise([*good, trial(STACK_STOP, 310.0)])
    assert bad["targets"] == {"round_trip_p99": False, "walks": False, "table_ii": True}
    assert not summarise([trial(WALKED, 100.0, 5.1)])["targets"]["table_ii"]
    assert not summarise([trial(WALKED, None, 1.0)])["targets"]["round_trip_p99"]  # no figure, no pass
    assert not summarise([trial(RIG_STOP)])["targets"]["table_ii"]  # nothing walked
    refused = summarise([{"outcome": NOT_RUN}])
    assert refused["not_run"] == 1 and not any(refused["targets"].values())


def test_deviation_in_percent_per_joint_and_cost():
    d = deviation_percent({"RMSE": [1.1, 2.0, 2.8, 9, 9, 9], "Cost": 3.0, "CostE": 2.2, "CostU": 0.8},
                          {"RMSE": [1.0, 2.0, 4.0, 1, 1, 1], "Cost": 3.0, "CostE": 2.0, "CostU": 1.0})
    assert d["RMSE"] == pytest.approx([10.0, 0.0, -30.0])
    assert d["Cost"] == 0.0 and d["worst"] == pytest.approx(30.0)  # CostE and CostU are Cost's parts
    assert d["CostE"] == pytest.approx(10.0) and d["CostU"] == pytest.approx(-20.0)


def test_memory_growth_is_the_slope_after_the_warm_up():
    samples = [(0.0, 1000), (5.0, 50_000)] + [(t, 50_000 + int(10 * t)) for t in range(10, 121, 5)]
    r = rss_growth(samples, warm_up_s=10.0)
    assert r["growth_kb_per_min"] == pytest.approx(600.0)  # 10 kB/s, the start-up's jump left out
    assert (r["start_kb"], r["end_kb"], r["max_kb"]) == (1000, 51_200, 51_200)
    assert rss_growth([(1.0, 5), (2.0, 6)], warm_up_s=60.0)["growth_kb_per_min"] is None


def test_a_bridge_that_closed_early_ends_the_table_where_the_leg_is_held_again():
    t = table_with_flag_from(protocol.RIG_HELD, 30)
    assert t["samples"] == 30 and t["rig_flags"] == {}


def test_a_stack_stall_loses_the_paper_gains_unbounded_and_not_with_the_adaptation_bound():
    """The stack-stall study's trial: no stall stays inside the limits; 20 ms of silence at
    1 s (the rig holding, then zero, then the queued states answered) loses the paper's
    gains within half a second, and the same with p̂ bounded to ±50 % does not."""
    gait, limits = load_gait(), BridgeLimits()
    assert stack_stall_run(PAPER_GAINS, 1000, 0, 1.0, gait, limits) is None
    lost_at = stack_stall_run(PAPER_GAINS, 1000, 20, 1.0, gait, limits)
    assert lost_at is not None and 1.02 < lost_at < 1.5
    bounded = ControllerGains(Kd=PAPER_GAINS.Kd, lam=PAPER_GAINS.lam, mu=PAPER_GAINS.mu, adaptation_bound=0.5)
    assert stack_stall_run(bounded, 1000, 20, 1.0, gait, limits) is None


def test_a_soaks_bag_is_complete_with_states_left_unanswered_and_not_with_one_lost(tmp_path):
    """A state the realtime controller superseded is the loop's, counted apart; a state
    missing from the bag is the bag's loss."""
    write_bag(tmp_path / "unanswered", "realtime", 20, lose_controller_state_of=7)
    assert bag_check(tmp_path / "unanswered", 20) == {
        "samples": 19, "lost_samples": 0, "unanswered_samples": 1, "expected": 20, "complete": True}
    write_bag(tmp_path / "lost", "realtime", 20, lose_state_of=7)
    lost = bag_check(tmp_path / "lost", 20)
    assert lost["lost_samples"] == 1 and not lost["complete"]
    assert not bag_check(tmp_path / "unanswered", 21)["complete"]  # a sample short of the trial


def test_the_machines_cpu_time_is_read_from_proc_stat_with_steal_apart():
    import os

    from benchmarks.timer_floor import machine_cpu_s

    tick = os.sysconf("SC_CLK_TCK")
    line = f"cpu  {3 * tick} {tick} {2 * tick} {10 * tick} {tick} 0 {tick} {tick // 2} 0 0\ncpu0 1 2 3\n"
    assert machine_cpu_s(line) == {"busy": 7.0, "idle": 11.0, "steal": 0.5}
    now = machine_cpu_s()  # this machine's own
    assert now["busy"] > 0 and now["idle"] > 0 and now["steal"] >= 0
    with pytest.raises(ValueError, match="total line"):
        machine_cpu_s("cpu0 1 2 3 4 5 6 7 8\n")
