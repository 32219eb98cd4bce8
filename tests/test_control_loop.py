"""The composed loop's ticks without ROS (control_loop.loop): read → update → write on the
core objects, realtime on a fake clock. Lockstep equals the offline loop bit for bit;
realtime answers every sample the control law's way and never waits for a missing
reference (held command, counted, then the watchdog's zero effort)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from control_loop.loop import ControlLoop
from controller_node.composed import LoopController
from controller_node.report import ControllerCounters
from controller_node.session import MISSING_REFERENCE, ControllerSession
from prosthesis_core.closed_loop import ClosedLoopSettings, plant_for, simulate
from prosthesis_core.controller import AdaptiveImpedanceController
from prosthesis_core.gains_file import ControllerParameters
from prosthesis_core.gait import load_gait
from prosthesis_core.params import LegParams, TreadmillParams
from prosthesis_core.plant import PlantConfig, PlantSimulator
from sim_node.node import SIM_OVERRUN
from sim_node.session import STATE_RULE, SimSession
from stack_common.handover import LatestValue, ObserverOutbox, ReferenceWindow
from stack_common.plant_run import PlantRun, PlantSample
from stack_contract.rules import FUTURE_STAMP
from tests.fake_clock import FakeClock

RATE = 1000.0


class Observed:
    """What the loop handed to its observers, in order."""

    def __init__(self) -> None:
        self.samples = []
        self.answers = []

    def sample(self, s) -> None:
        self.samples.append(s)

    def answer(self, a) -> None:
        self.answers.append(a)


def build(mode: str, n: int, references: range | None, clock: FakeClock | None = None,
          params: ControllerParameters | None = None):
    gait = load_gait()
    settings = ClosedLoopSettings(duration_s=n / RATE)
    plant = PlantSimulator(plant_for(settings, 1.0, LegParams()), TreadmillParams(), PlantConfig(RATE, 4),
                           settings.initial_state(gait))
    sim = SimSession(plant, PlantRun("sim_node", mode, RATE, lambda _t: None), n)
    window = ReferenceWindow()
    for k in references if references is not None else range(n):
        window.put(k, gait.sample(k / RATE))
    session = ControllerSession(params or ControllerParameters())
    counters = ControllerCounters(lambda _t: None)
    wall = (lambda: clock() * 1e-9) if clock is not None else None
    controller = LoopController(session, counters, window, LatestValue(),
                                **({"clock": wall} if wall else {}))
    observed = Observed()
    kwargs = {"clock_ns": clock, "sleep": clock.sleep, "perf": wall} if clock is not None else {}
    loop = ControlLoop(sim, controller, ObserverOutbox(synchronous=True), observed.sample, observed.answer,
                       realtime=mode == "realtime", rate_hz=RATE, overrun=SIM_OVERRUN, **kwargs)
    return loop, observed, window, gait


def test_lockstep_ticks_equal_the_offline_loop_bit_for_bit():
    n = 300
    loop, observed, _, _ = build("lockstep", n, None)
    loop.run()
    offline = simulate(settings=ClosedLoopSettings(duration_s=n / RATE))
    x = np.array([s.state for s in observed.samples])
    u = np.array([a.effort for a in observed.answers])
    np.testing.assert_array_equal(x, offline.x)
    np.testing.assert_array_equal(u, offline.u)
    np.testing.assert_array_equal(np.array([s.grf for s in observed.samples]), offline.grf)
    assert loop.plant.run.steps == n and loop.plant.run.late_commands == 0


def test_realtime_each_command_is_the_control_law_for_its_state():
    """On a fake clock: every sample answered in order, each effort the one a fresh core
    controller computes for the same state, GRF and reference."""
    clock = FakeClock()
    loop, observed, _, gait = build("realtime", 200, None, clock)
    loop.run()
    core = AdaptiveImpedanceController(loop.controller.session.controller.config)
    assert [a.k for a in observed.answers] == list(range(200))
    for s, a in zip(observed.samples, observed.answers, strict=True):
        ref = gait.sample(s.k / RATE)
        u = core.step(s.state[:3], s.state[3:], s.grf, ref[0:3], ref[3:6], ref[6:9])
        np.testing.assert_array_equal(a.effort, u)
    # Sample k + 1 carries the effort that answered k: applied at once, over its period.
    for before, after in zip(observed.samples, observed.samples[1:], strict=False):
        np.testing.assert_array_equal(after.effort, observed.answers[before.k].effort)
    assert loop.fixed_rate.missed_periods == 0 and all(s <= 1e-3 for s in clock.sleeps)


def test_a_missing_reference_holds_the_command_counts_it_then_the_watchdog_zeroes():
    """References stop at sample 100 (a stalled reference node): the loop keeps its period
    (never a wait), holds the newest command, counts each unanswerable sample, and after
    state_timeout_s (50 ms) applies the watchdog's zero effort."""
    clock = FakeClock()
    loop, observed, _, _ = build("realtime", 300, range(100), clock)
    loop.run()
    run, counters = loop.plant.run, loop.controller.counters
    assert run.steps == 300 and loop.fixed_rate.missed_periods == 0
    assert all(s <= 1e-3 + 1e-12 for s in clock.sleeps)  # no tick waited beyond its deadline
    held = [s.effort for s in observed.samples[101:150]]
    assert all(np.array_equal(e, observed.answers[99].effort) for e in held)
    # 200 unanswerable samples: each a late command, but for the watchdog's zero answers (one
    # every state_timeout_s); 100..298 superseded unanswered, 299 still pending at the end.
    assert counters.watchdog_events >= 3
    assert run.late_commands + counters.watchdog_events == 200
    assert counters.rejects.counts[MISSING_REFERENCE] == 199
    assert all(np.all(s.effort == 0.0) for s in observed.samples[160:])


def test_the_first_period_waits_until_the_references_reach_the_start_lookahead():
    """A reference node slow to start: references 0..19 in at sample 0's answer, the rest
    put by another thread later. The first period starts only once sample 100's is in, and
    then every sample is answered in its own period."""
    clock = FakeClock()
    loop, observed, window, gait = build("realtime", 300, range(20), clock)
    loop.controller.start_lookahead = 100
    at_start = []
    loop.on_realtime_start = lambda: at_start.append(window.newest)

    def late_references() -> None:
        time.sleep(0.05)
        for k in range(20, 300):
            window.put(k, gait.sample(k / RATE))

    writer = threading.Thread(target=late_references)
    writer.start()
    loop.run()
    writer.join()
    assert at_start[0] >= 100 and loop.controller.lookahead_in_time
    assert [a.k for a in observed.answers] == list(range(300)) and loop.plant.run.late_commands == 0


def test_references_that_never_reach_the_start_lookahead_end_the_wait_at_the_startup_timeout():
    """On the real clock (the wait's bound is startup_timeout_s): the loop then runs, the
    samples without a reference counted as ever."""
    loop, observed, _, _ = build("realtime", 40, range(20))
    loop.controller.start_lookahead = 100
    loop.controller.session.startup_timeout_s = 0.2
    loop.run()
    assert not loop.controller.lookahead_in_time and loop.controller.lookahead_waited_s >= 0.2
    assert loop.plant.run.steps == 40 and [a.k for a in observed.answers][:20] == list(range(20))
    assert loop.controller.counters.rejects.counts[MISSING_REFERENCE] >= 1


def test_a_jump_in_the_plants_samples_is_answered_not_taken_for_a_future_stamp():
    """A rig's states lost in a burst: the bridge's next sample is 60 periods on, at once. A
    topic's stamp that far ahead of the newest would be rejected (future_stamp); the
    plant's own sample, in the process, is the clock."""
    clock = FakeClock()
    loop, _, _, gait = build("realtime", 200, None, clock)
    controller = loop.controller
    state = loop.plant.sample().state
    for k in (0, 1, 2, 62, 63):
        answer = controller.answer(PlantSample(k, state, np.zeros(3), (0.0, 0.0)), wait=False)
        assert answer is not None and answer.k == k, k
    assert FUTURE_STAMP not in controller.counters.rejects.counts


def test_a_parameter_set_reaches_the_loop_at_its_next_tick():
    clock = FakeClock()
    loop, observed, _, _ = build("realtime", 50, None, clock)
    loop.on_tick = lambda k: loop.controller.parameter_sets.put(limited) if k == 19 else None
    limit = [1.0, 1.0, 1.0]
    base = ControllerParameters()
    limited = ControllerParameters(base.gains, base.impedance, {**base.node, "effort_limit": limit})
    loop.run()
    assert any(np.any(np.abs(a.effort) > 1.0) for a in observed.answers[:20])
    assert all(np.all(np.abs(a.effort) <= 1.0) for a in observed.answers[20:])


@pytest.mark.parametrize("stall_s", [0.02, 0.3])
def test_a_stalled_machine_costs_missed_periods_and_every_sample_is_still_answered(stall_s):
    clock = FakeClock()
    loop, observed, _, _ = build("realtime", 400, None, clock)
    loop.on_tick = lambda k: clock.advance(stall_s) if k == 100 else None
    loop.run()
    assert [a.k for a in observed.answers] == list(range(400))
    assert loop.fixed_rate.missed_periods == pytest.approx(stall_s * RATE, abs=1)
    assert loop.plant.run.max_tick_lateness_s >= stall_s - 1e-3


def test_per_node_parameters_survive_rcl_and_keep_their_yaml_types():
    # NAME:=VALUE before --ros-args is rcl's (deprecated) remap syntax: rcl removes it from
    # argv, so the process takes NAME=VALUE.
    from rclpy.utilities import remove_ros_args

    from control_loop.process import parse_options

    argv = ["control_loop", "--sim", "mode=lockstep", "--controller", "use_sim_time=true",
            "--sim", "rate_hz=1000", "--sim", "gait_csv=/a b/g.csv", "--ros-args", "-p", "x:=1"]
    options = parse_options(remove_ros_args(argv)[1:])
    assert options.sim == [("mode", "lockstep"), ("rate_hz", 1000), ("gait_csv", "/a b/g.csv")]
    assert options.controller == [("use_sim_time", True)]


def test_the_command_beat_is_on_in_realtime_unless_turned_off():
    from control_loop.process import command_beat, parse_options
    from stack_common.handover import NO_BEAT, CommandBeat

    on = command_beat(parse_options([]), realtime=True, rate_hz=500.0)
    assert isinstance(on, CommandBeat) and on.period_s == 0.002
    assert command_beat(parse_options(["--beat", "off"]), realtime=True, rate_hz=1000.0) is NO_BEAT
    assert command_beat(parse_options([]), realtime=False, rate_hz=1000.0) is NO_BEAT  # lockstep


def test_an_unknown_beat_exits_2_naming_it(capsys):
    from control_loop.process import parse_options

    with pytest.raises(SystemExit) as exc:
        parse_options(["--beat", "sometimes"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--beat" in err and "'sometimes'" in err


@pytest.mark.parametrize("bad", ["mode:=lockstep", "mode", "=1", "a b=1"])
def test_a_malformed_per_node_parameter_exits_2_naming_it(bad, capsys):
    from control_loop.process import parse_options

    with pytest.raises(SystemExit) as exc:
        parse_options(["--sim", bad])
    assert exc.value.code == 2
    assert repr(bad) in capsys.readouterr().err


def test_a_leg_driven_beyond_the_contracts_bounds_ends_the_composed_run_there():
    """From sample 50 the 'controller' answers with the contract's largest effort: the leg
    leaves the contract's bounds within a few periods, the loop stops at the first state
    beyond them, and no observer ever sees that state (as the standalone sim never
    publishes it)."""
    loop, observed, _, _ = build("lockstep", 300, None)
    answer = loop.controller.answer

    def runaway(sample, wait):
        a = answer(sample, wait)
        if sample.k >= 50:
            a.effort = np.full(3, 1e4)
        return a

    loop.controller.answer = runaway
    loop.run()
    sim = loop.plant
    assert sim.left_bounds is not None and "left the contract's bounds at sample" in sim.left_bounds
    assert sim.complete and 50 < sim.k < 300
    assert [s.k for s in observed.samples] == list(range(sim.k))
    assert all(STATE_RULE.violation([*s.state.tolist(), *s.effort.tolist()]) is None
               for s in observed.samples)
    assert STATE_RULE.violation([*sim.plant.state.tolist(), *sim.effort.tolist()]) is not None
