"""The plant's trial apart from ROS: the start-up gate, the state/answer pairing and counters
(stack_common.plant_run), and the sim's samples and periods (sim_node.session)."""

from __future__ import annotations

import numpy as np
import pytest

from prosthesis_core.params import LegParams, TreadmillParams
from prosthesis_core.plant import PlantConfig, PlantSimulator
from sim_node.session import SimSession
from stack_common.plant_run import START, TIMED_OUT, WAIT, PlantRun, StartGate

X0 = np.array([0.0, 0.3, -0.2, 0.0, 0.0, 0.0])


def session(mode: str = "lockstep", n: int | None = 10) -> SimSession:
    plant = PlantSimulator(LegParams(), TreadmillParams(), PlantConfig(1000.0, 4), X0)
    return SimSession(plant, PlantRun("sim_node", mode, 1000.0, lambda _text: None), n)


def test_the_gate_waits_for_readers_then_the_settle_time():
    gate = StartGate(started_waiting=0.0, timeout_s=30.0, settle_s=0.2)
    assert gate.poll(False, 1.0) == WAIT
    assert gate.poll(True, 2.0) == WAIT  # matched now: 0.2 s more
    assert gate.poll(True, 2.1) == WAIT
    assert gate.poll(True, 2.2) == START


def test_the_gate_times_out_without_readers():
    gate = StartGate(started_waiting=0.0, timeout_s=30.0, settle_s=0.2)
    assert gate.poll(False, 29.9) == WAIT and gate.poll(False, 30.1) == TIMED_OUT


def test_advance_is_one_period_of_the_core_plant():
    s = session()
    reference = PlantSimulator(LegParams(), TreadmillParams(), PlantConfig(1000.0, 4), X0)
    for effort in (np.array([10.0, 1.0, -2.0]), np.array([0.0, 3.0, 4.0])):
        sample = s.sample()
        s.advance(effort)
        reference.step(effort)
        assert s.k == sample.k + 1
        np.testing.assert_array_equal(s.sample().state, reference.state)
        np.testing.assert_array_equal(s.sample().effort, effort)
        assert s.sample().grf == (reference.grf[0], reference.grf[1])


def test_a_sample_is_not_overwritten_by_the_next_period():
    s = session()
    sample = s.sample()
    before = sample.state.copy()
    s.advance(np.array([100.0, 10.0, 10.0]))
    np.testing.assert_array_equal(sample.state, before)


def test_lockstep_pairs_each_command_with_the_oldest_state_and_the_first_is_the_hand_shake():
    s = session("lockstep")
    s.run.begin(0.0)
    s.published(0, 0.0)
    assert s.on_command(np.zeros(3), 2.5)  # sample 0's answer: the hand-shake
    s.advance(np.zeros(3))
    s.published(1, 3.0)
    assert s.on_command(np.zeros(3), 3.0004)
    assert s.run.first_answer_s == pytest.approx(2.5)
    assert len(s.run.latency) == 1 and s.run.latency.percentiles_us()["max_us"] == pytest.approx(400, abs=1)
    summary = s.run.summary(10.0)
    assert summary["steps"] == 1 and summary["first_answer_ms"] == pytest.approx(2500)
    assert summary["wall_time_s"] == pytest.approx(7.5)  # the trial clock started with sample 0's answer


def test_realtime_applies_the_newest_command_and_counts_a_tick_without_one_late():
    s = session("realtime")
    s.run.begin(0.0)
    s.on_command(np.array([1.0, 2.0, 3.0]), 0.001)
    s.on_command(np.array([4.0, 5.0, 6.0]), 0.0015)
    np.testing.assert_array_equal(s.realtime_effort(), [4.0, 5.0, 6.0])
    assert s.run.late_commands == 0
    np.testing.assert_array_equal(s.realtime_effort(), [4.0, 5.0, 6.0])  # nothing new: held
    assert s.run.late_commands == 1


def test_realtime_latency_pairs_by_the_sample_the_controller_state_names():
    s = session("realtime")
    s.run.begin(0.0)
    for k, t in ((1, 1.0), (2, 1.001), (3, 1.002)):
        s.published(k, t)
    s.on_command(np.zeros(3), 1.0023)
    s.answered(3)  # the command answered sample 3: 0.3 ms; 1 and 2 were never answered
    assert len(s.run.latency) == 1
    assert s.run.latency.percentiles_us()["max_us"] == pytest.approx(300, abs=1)


def test_the_run_is_complete_after_n_periods():
    s = session(n=3)
    for _ in range(3):
        assert not s.complete
        s.advance(np.zeros(3))
    assert s.complete and s.run.summary(1.0)["steps"] == 3
