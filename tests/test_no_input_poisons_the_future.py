"""No input poisons the future, without middleware: the future-stamp rule
(stack_contract.freshness), the controller session's recovery from zero effort with its
hold-off, the offline analysis flagging what the controller flags, and the launch summary
failing a run in which the controller zeroed its effort or the safety layer latched.

The ROS probes (the same inputs sent to the running nodes, and through launch.sh) are in
tests/test_ros_poisoning.py.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from analysis.bag import open_bag
from analysis.synthetic import trial_messages
from analysis.trial import analyse
from controller_node.session import (
    NON_FINITE_EFFORT,
    RECOVERY_HOLD_OFF_S,
    WATCHDOG,
    ControllerSession,
)
from prosthesis_core.closed_loop import ClosedLoopSettings, simulate
from prosthesis_core.controller import PAPER_GAINS, AdaptiveImpedanceController, ControllerConfig
from prosthesis_core.gains_file import ControllerParameters
from prosthesis_core.gait import csu_gait
from prosthesis_core.impedance import ImpedanceModel
from prosthesis_core.params import LegParams, TreadmillParams
from prosthesis_core.plant import PlantConfig, PlantSimulator
from recorder import summary
from recorder.bag import BagWriter
from stack_common import contract as c
from stack_common.diagnostics import OK, diagnostic_cdr
from stack_contract import cdr, names, samples
from stack_contract.freshness import ADOPT_AFTER, PlantClock
from stack_contract.rules import FUTURE_BOUND_S, REFERENCE_WINDOW_SAMPLES
from tests.mcap_helpers import write_mcap

RATE = 1000.0
MS = 1_000_000  # ns


def ns(k: int) -> int:
    return names.stamp_ns(k, RATE)


# --- the future-stamp rule ------------------------------------------------------------------------

def test_a_stamp_beyond_the_bound_is_rejected_and_moves_nothing():
    clock = PlantClock()
    assert clock.offer(ns(0), 10.0, "state") is None
    assert clock.offer(ns(1), 10.001, "state") is None
    for i in range(3):  # the probe: three GRFs 100 s ahead
        rejected = clock.check(ns(100_000 + i), 10.002, "GRF")
        assert rejected.reason == "future_stamp" and "100" in rejected.detail
    assert clock.newest_ns == ns(1)
    assert clock.check(ns(2), 10.002, "GRF") is None


def test_the_wall_time_since_the_newest_state_widens_the_bound():
    """A plant that paused (a rig link that lost packets) is followed where it went on."""
    clock = PlantClock()
    assert clock.offer(ns(0), 5.0, "state") is None
    assert clock.offer(ns(2000), 5.01, "state") is not None  # 2 s ahead, 10 ms later: no
    assert clock.offer(ns(2000), 7.0, "state") is None  # 2 s ahead, 2 s later: yes
    assert clock.newest_ns == ns(2000)


def test_before_the_first_state_the_clock_stands_at_sample_0_without_allowance():
    clock = PlantClock()
    assert clock.check(int(FUTURE_BOUND_S * 1e9), 1e6, "GRF") is None
    assert clock.check(int(FUTURE_BOUND_S * 1e9) + 1, 1e6, "GRF") is not None


def test_a_jump_of_the_plant_is_adopted_only_when_its_old_stream_has_ended():
    clock = PlantClock()
    clock.offer(ns(10), 1.0, "state")
    # a forged stream beside the live plant: never adopted
    for i in range(3 * ADOPT_AFTER):
        assert clock.offer(ns(100_000 + i), 1.0 + i * 1e-4, "state") is not None
        assert clock.offer(ns(11 + i), 1.0 + i * 1e-4, "state") is None
    # the plant's own stream went on from far ahead (its reader's times bunched): adopted after
    # ADOPT_AFTER in a row
    verdicts = [clock.offer(ns(50_000 + i), 2.0, "state") for i in range(ADOPT_AFTER)]
    assert all(v is not None for v in verdicts[:-1]) and verdicts[-1] is None
    assert clock.newest_ns == ns(50_000 + ADOPT_AFTER - 1) and clock.jumps_adopted == 1


def test_the_batch_rule_agrees_with_the_one_message_rule():
    rng = np.random.default_rng(14)
    for trial in range(40):
        n = 60
        ks = np.cumsum(rng.integers(0, 3, n))
        times = 0.5 + np.cumsum(rng.uniform(0, 2e-3, n))
        for at in rng.integers(0, n, 3):
            ks[at] += rng.choice([80, 100_000, 10**7])
        stamps = ks * MS
        one, many = PlantClock(), PlantClock()
        ok_one = [one.offer(int(s), float(t), "x") is None for s, t in zip(stamps, times, strict=True)]
        ok_many, rejected = many.offer_many(stamps, times, "x")
        assert ok_many.tolist() == ok_one and (one.newest_ns, one.at_s) == (many.newest_ns, many.at_s)
        assert [i for i, _ in rejected] == [i for i, ok in enumerate(ok_one) if not ok]
        # a GRF checked against the clock as it stood when the GRF arrived
        grf_times = times - 1e-4
        grf_ok, _ = many.check_many(stamps + 40 * MS, grf_times, "y")
        replay = PlantClock()
        expect = []
        for s, t, gt in zip(stamps, times, grf_times, strict=True):
            expect.append(replay.check(int(s) + 40 * MS, float(gt), "y") is None)
            replay.offer(int(s), float(t), "x")
        assert grf_ok.tolist() == expect, trial


# --- the controller session -----------------------------------------------------------------------

class Plant:
    """Feeds a session the bundled gait's samples as a plant and reference node would."""

    def __init__(self, session: ControllerSession) -> None:
        self.session = session
        self.gait = csu_gait()
        self.now = 100.0

    def reference(self, k: int) -> None:
        sample = samples.ReferenceSample(k, self.gait.sample(k / RATE))
        assert self.session.on_reference(sample, self.now) == []

    def state(self, k: int, dq=None, **grf):
        x = self.gait.sample(k / RATE)[:6]
        self.session.on_grf(samples.GrfSample(k, ns(k), grf.get("fx", 20.0), grf.get("fz", 100.0)), self.now)
        sample = samples.JointSample(k, ns(k), x[:3], x[3:] if dq is None else np.asarray(dq), None)
        self.now += 1e-3
        return self.session.on_state(sample, self.now)


@pytest.fixture
def plant():
    p = Plant(ControllerSession(ControllerParameters()))
    for k in range(400):
        p.reference(k)
    return p


def test_future_grfs_do_not_make_later_states_stale(plant):
    for k in range(50):
        answer, rejected = plant.state(k)
        assert answer.stepped and rejected == []
    for i in range(3):  # the probe: three /grf 100 s ahead
        rejected = plant.session.on_grf(samples.GrfSample(100_050 + i, ns(100_050 + i), 0.0, 0.0), plant.now)
        assert [reason for reason, _ in rejected] == ["future_stamp"]
    for k in range(50, 150):
        answer, rejected = plant.state(k)
        assert answer is not None and answer.stepped and not answer.zeroed, (k, rejected)
    assert plant.session.zero_effort_events == {}


def test_future_grf_and_state_are_rejected_with_the_reason(plant):
    plant.state(0)
    [(reason, detail)] = plant.session.on_grf(samples.GrfSample(100_000, ns(100_000), 0.0, 0.0), plant.now)
    assert reason == "future_stamp" and "GRF of sample 100000" in detail
    answer, [(reason, _)] = plant.session.on_state(samples.JointSample(100_000, ns(100_000), np.zeros(3),
                                                                       np.zeros(3), None), plant.now)
    assert answer is None and reason == "future_stamp"
    assert plant.state(1)[0].k == 1  # the real plant goes on


def test_references_beyond_the_window_are_refused_and_keep_the_near_ones(plant):
    far = [samples.ReferenceSample(1_000_000 + i, np.zeros(9)) for i in range(REFERENCE_WINDOW_SAMPLES + 10)]
    assert all(plant.session.on_reference(r, plant.now)[0][0] == "future_stamp" for r in far)
    for k in range(300):
        assert plant.state(k)[0].stepped


def hold_off(session) -> int:
    return max(1, round(RECOVERY_HOLD_OFF_S * session.rate_hz))


def test_after_a_silent_plant_the_first_valid_state_is_answered_again(plant):
    s = plant.session
    for k in range(20):
        plant.state(k)
    plant.now += 1.0  # no state at all for 1 s: the watchdog
    answer, _, message = s.watchdog(plant.now)
    assert np.all(answer.effort == 0) and "no valid state" in message and s.zeroed
    assert s.zero_effort_events == {}  # not yet: it counts once the plant is seen sending
    answer = plant.state(20)[0]
    assert not answer.zeroed and np.any(answer.effort != 0) and s.zeroed is None
    assert s.zero_effort_events == {WATCHDOG: 1} and s.recoveries == 1 and s.zero_effort_samples == 0


def test_after_rejected_input_zero_effort_holds_off_for_valid_samples_in_a_row(plant):
    s = plant.session
    for k in range(20):
        plant.state(k)
    plant.now += 1.0
    s.watchdog(plant.now)
    for _ in range(20, 30):  # the plant sends, but nothing valid (the probe's q̇ = 1e200)
        s.state_rejected()
    efforts = [plant.state(k)[0] for k in range(30, 30 + hold_off(s) + 5)]
    assert all(a.zeroed and np.all(a.effort == 0) and a.stepped for a in efforts[:hold_off(s)])
    assert all(not a.zeroed and np.any(a.effort != 0) for a in efforts[hold_off(s):])
    assert s.zero_effort_events == {WATCHDOG: 1} and s.recoveries == 1
    assert s.zero_effort_samples == hold_off(s) == s.hold_off_samples == 10


def test_a_rejected_state_during_the_hold_off_starts_it_over(plant):
    s = plant.session
    plant.state(0)
    plant.now += 1.0
    s.watchdog(plant.now)
    s.state_rejected()
    for k in range(1, 6):
        plant.state(k)
    s.state_rejected()  # e.g. out_of_range: the count of valid samples in a row restarts
    answers = [plant.state(k)[0] for k in range(6, 6 + hold_off(s) + 1)]
    assert all(a.zeroed for a in answers[:-1]) and not answers[-1].zeroed


def test_a_watchdog_after_the_plants_last_sample_is_not_an_episode(plant):
    s = plant.session
    for k in range(10):
        plant.state(k)
    plant.now += 1.0
    s.watchdog(plant.now)
    plant.now += 1.0
    s.watchdog(plant.now)
    assert s.zeroed and s.zero_effort_events == {}


def test_a_non_finite_effort_zeroes_restarts_the_controller_and_recovers(plant):
    s = plant.session
    for k in range(10):
        plant.state(k)
    p_hat0 = s.controller.config.initial_parameter_estimate()
    s.controller.p_hat[3] = math.nan  # the core's state gone non-finite
    answer, _ = plant.state(10)
    assert answer.zeroed and np.all(answer.effort == 0) and np.all(np.isfinite(answer.monitor))
    np.testing.assert_array_equal(s.controller.p_hat, p_hat0)
    assert np.all(s.controller.deviation == 0)
    assert s.zero_effort_events == {NON_FINITE_EFFORT: 1}
    answers = [plant.state(k)[0] for k in range(11, 12 + hold_off(s))]
    assert all(a.zeroed for a in answers[:-1])
    assert not answers[-1].zeroed and np.all(np.isfinite(answers[-1].effort)) and s.recoveries == 1


# --- the analysis flags what the controller flags -------------------------------------------------

def test_the_analysis_drops_future_stamps_and_keeps_table_ii(tmp_path):
    trial = simulate(settings=ClosedLoopSettings(duration_s=0.3))
    clean = list(trial_messages(trial))
    poisoned = []
    for topic, log_time, payload in clean:
        poisoned.append((topic, log_time, payload))
        if topic == "/joint_states" and log_time == ns(100):  # after sample 100: the probes
            for i in range(3):
                poisoned.append(("/grf", log_time + 1000 + i,
                                 cdr.wrench_stamped_writer(ns(100_000 + i), names.GRF_FRAME, (0, 0, 1.0),
                                                           (0, 0, 0)).bytes()))
            poisoned.append(("/controller/state", log_time + 2000,
                             samples.controller_state_cdr(100.0, np.zeros(20), np.zeros(3), np.zeros(3))))
            poisoned.append(("/reference", log_time + 3000,
                             samples.reference_cdr(200_000, RATE, np.zeros(9))))
            poisoned.append(("/joint_states", log_time + 4000,
                             samples.joint_state_cdr(300_000, RATE, np.zeros(6), np.zeros(3))))
    good = analyse(open_bag(write_mcap(tmp_path / "clean.mcap", clean)))
    bad = analyse(open_bag(write_mcap(tmp_path / "poisoned.mcap", poisoned)))
    assert bad.rejections.counts == {"/grf: future_stamp": 3, "/controller/state: future_stamp": 1,
                                     "/reference: future_stamp": 1, "/joint_states: future_stamp": 1}
    assert bad.table == good.table and bad.completeness.missing == 0 and bad.samples == 300


# --- the summary fails a run that zeroed the effort or latched --------------------------------------

def _bag_with_reports(path, reports: dict[str, dict]) -> None:
    bag = BagWriter(path)
    # The bag's topics by their resolved names, as the recorder stores them.
    topics = {name: bag.add_topic(names.resolve(name), msg_type, []) for name, msg_type, _ in c.TOPICS}
    for k in range(20):
        t = k * MS
        bag.write(topics[c.REFERENCE], samples.reference_cdr(k, RATE, np.zeros(9)), t, t)
        bag.write(topics[c.JOINT_STATES], samples.joint_state_cdr(k, RATE, np.zeros(6), np.zeros(3)), t, t)
        bag.write(topics[c.CONTROLLER_STATE],
                  samples.controller_state_cdr(k / RATE, np.zeros(20), np.zeros(3), np.zeros(3)), t, t)
    for name, values in reports.items():
        report = diagnostic_cdr(names.stamp_ns(20, RATE), name, OK, "finished", values)
        bag.write(topics[c.DIAGNOSTICS], report, 20 * MS, 20 * MS)
    bag.close()


def test_the_summary_fails_a_run_whose_controller_zeroed_its_effort(tmp_path, capsys):
    _bag_with_reports(tmp_path / "bag", {
        c.SIM_NODE: {"mode": "realtime", "steps": 20},
        c.CONTROLLER_NODE: {"zero_effort_events": 2, "zero_effort_events.watchdog": 2,
                            "zero_effort_samples": 100, "zero_effort_recoveries": 2,
                            "zero_effort_hold_off_samples": 50,
                            "zero_effort_last": "no valid state for 0.060 s (state_timeout_s 0.05): "
                                                "zero effort"}})
    assert summary.main([str(tmp_path / "bag")]) == summary.SAFETY_EVENT
    err = capsys.readouterr().err
    assert "the controller zeroed its effort 2 time(s) (watchdog ×2)" in err and "no valid state" in err


def test_the_summary_fails_a_run_whose_safety_layer_latched(tmp_path, capsys):
    _bag_with_reports(tmp_path / "bag", {
        c.BRIDGE_NODE: {"mode": "realtime", "steps": 20, "position_faults": 1, "other_faults": 0,
                        "fault_resets": 0, "latched_fault": "knee 2.31 rad outside [-0.2, 2]"}})
    assert summary.main([str(tmp_path / "bag")]) == summary.SAFETY_EVENT
    assert "the safety layer latched 1 time(s) (0 reset(s)): knee 2.31 rad" in capsys.readouterr().err


def test_the_summary_passes_a_run_without_either(tmp_path):
    _bag_with_reports(tmp_path / "bag", {c.SIM_NODE: {"mode": "realtime", "steps": 20},
                                         c.CONTROLLER_NODE: {"zero_effort_events": 0}})
    assert summary.main([str(tmp_path / "bag")]) == 0


def _hip_after_zero_effort(start: int, n: int, samples: int) -> float:
    """The largest |q1| (m) over ``samples`` of the paper's closed loop with the effort zero
    for ``n`` samples from ``start`` (the controller not stepped then, as during an episode),
    the effort clamped to the controller's default effort_limit as the session does."""
    gait = csu_gait()
    limit = np.array(ControllerParameters().node["effort_limit"])
    leg = LegParams()
    plant = PlantSimulator(leg, TreadmillParams(), PlantConfig(RATE, 4), gait.sample(0.0)[:6])
    ctrl = AdaptiveImpedanceController(ControllerConfig(gains=PAPER_GAINS, impedance=ImpedanceModel(),
                                                        model=leg, rate_hz=RATE))
    hip = 0.0
    for k in range(samples):
        x, r = plant.state, gait.sample(k / RATE)
        u = np.zeros(3) if start <= k < start + n else ctrl.step(x[:3], x[3:], plant.grf, r[0:3], r[3:6],
                                                                  r[6:9])
        plant.step(np.clip(u, -limit, limit))
        hip = max(hip, abs(plant.state[0]))
        if hip > 0.5:
            break
    return hip


def test_zero_effort_is_a_disturbance_one_sample_is_ridden_out_two_are_not():
    """Why the hold-off is short (session.py): with the paper's gains two samples of zero
    effort at t = 0.313 s make the hip run beyond the offline loop's ±0.5 m ~0.25 s later."""
    assert _hip_after_zero_effort(313, 1, 900) < 0.1
    assert _hip_after_zero_effort(313, 2, 900) > 0.5
