"""No input poisons the future, against the running nodes: each probe that once left the
leg without effort for the rest of a run (or integrated nonsense) sent again, in-process
on a private context, and through launch.sh.

* three /grf stamped 100 s ahead made every later state stale (zero effort 4.9 s, exit 0);
* ten /joint_states with q̇ = 1e200 latched the controller in "non-finite effort";
* one command of 1e300 was integrated by the sim (4355 NaN states).

ROS domain ids 45–49 are this file's.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from geometry_msgs.msg import WrenchStamped
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from analysis.bag import open_bag
from analysis.trial import analyse
from controller_node.node import ControllerNode
from prosthesis_core.closed_loop import ClosedLoopSettings, simulate
from reference_node.node import ReferenceNode
from sim_node.node import SimNode
from stack_common import contract as c
from stack_common.conversions import clock_msg, grf_msg, joint_state_msg
from stack_contract.rules import VALUE_RULES
from tests.ros_helpers import RATE, FakeController, FakePlant, executor_for, ros_context, spin_for, spin_until

ROOT = Path(__file__).resolve().parent.parent
LAUNCH = ROOT / "ros2_ws" / "launch.sh"
TIMEOUT_S = 0.2


@pytest.fixture
def stack():
    """A controller (watchdog 0.2 s) and a test node playing plant and reference."""
    with ros_context(45) as context:
        controller = ControllerNode(context=context, parameter_overrides=[
            Parameter("state_timeout_s", value=TIMEOUT_S), Parameter("reference_timeout_s", value=1.0)])
        plant = FakePlant(context)
        with executor_for(context, controller, plant) as executor:
            assert spin_until(executor, lambda: controller.pub_cmd.get_subscription_count() >= 1
                              and plant.pub_state.get_subscription_count() >= 1
                              and plant.pub_ref.get_subscription_count() >= 1)
            plant.references(0, 600)
            spin_for(executor, 0.2)
            yield controller, plant, executor


def answer_each(executor, plant, ks) -> list[np.ndarray]:
    """Each state of ``ks`` sent and its command awaited, as a lockstep plant does."""
    first = len(plant.commands)
    for n, k in enumerate(ks, start=1):
        plant.state(k)
        assert spin_until(executor, lambda n=n: len(plant.commands) >= first + n), f"sample {k} unanswered"
    return plant.commands[first:]


def diagnostics(controller, plant, executor) -> dict:
    """The controller's report as of now (an earlier one of its 2 Hz timer may still be in
    flight: wait for the one that has seen the last answer and every rejection)."""
    controller._publish_diagnostics()  # noqa: SLF001 - the 2 Hz report, now
    want = {"rejected_total": str(controller.rejects.total),
            "last_sample": str(controller.session.last_answered)}
    assert spin_until(executor, lambda: all(plant.diagnostics.get(k) == v for k, v in want.items()),
                      timeout_s=3)
    return plant.diagnostics


def test_grfs_from_the_future_do_not_make_later_states_stale(stack):
    controller, plant, executor = stack
    answer_each(executor, plant, range(50))
    for i in range(3):
        plant.pub_grf.publish(grf_msg(100_000 + i, RATE, 10.0, 50.0))  # 100 s ahead
        spin_for(executor, 0.02)
    later = answer_each(executor, plant, range(50, 150))
    assert all(np.any(cmd != 0.0) for cmd in later)  # every later state answered by the controller
    d = diagnostics(controller, plant, executor)
    assert d["rejected.future_stamp"] == "3" and "rejected.stale" not in d
    assert d["zero_effort_events"] == "0" and controller.session.last_answered == 149


def test_absurd_velocities_are_rejected_and_zero_effort_recovers_after_the_hold_off(stack):
    controller, plant, executor = stack
    answer_each(executor, plant, range(20))
    steps = controller.session.controller.steps
    # ten states with q̇ = 1e200, spread over twice the watchdog's timeout
    for k in range(20, 30):
        plant.state(k, msg=plant.bad_state(k, velocity=[0.0, 1e200, 0.0]))
        spin_for(executor, 2 * TIMEOUT_S / 10)
    assert controller.rejects.counts["out_of_range"] == 10 and controller.session.controller.steps == steps
    assert spin_until(executor, lambda: controller.session.zeroed is not None)  # the watchdog: zero effort
    hold_off = controller.session.hold_off_samples
    after = answer_each(executor, plant, range(30, 30 + hold_off + 20))
    assert all(np.all(cmd == 0.0) for cmd in after[:hold_off])
    assert all(np.any(cmd != 0.0) for cmd in after[hold_off:])  # recovered by itself
    assert controller.session.zeroed is None
    # (Not /diagnostics' zero_effort now: waiting for the report leaves the plant silent for
    # longer than the watchdog's timeout, which zeroes the effort again, uncounted.)
    d = diagnostics(controller, plant, executor)
    assert d["zero_effort_events.watchdog"] == "1"
    assert d["zero_effort_recoveries"] == "1" and d["zero_effort_samples"] == str(hold_off)


def test_a_state_from_the_future_is_rejected_and_the_plant_goes_on(stack):
    controller, plant, executor = stack
    answer_each(executor, plant, range(10))
    plant.state(100_000)  # a forged state 100 s ahead
    assert spin_until(executor, lambda: controller.rejects.counts.get("future_stamp") == 1)
    assert len(answer_each(executor, plant, range(10, 40))) == 30
    assert controller.session.last_answered == 39 and controller.session.zeroed is None


def test_a_non_finite_effort_zeroes_restarts_and_recovers(stack):
    controller, plant, executor = stack
    answer_each(executor, plant, range(10))
    controller.session.controller.p_hat[3] = float("nan")  # the core's state gone non-finite
    hold_off = controller.session.hold_off_samples
    after = answer_each(executor, plant, range(10, 11 + hold_off + 10))
    assert all(np.all(cmd == 0.0) for cmd in after[:1 + hold_off])
    assert all(np.any(cmd != 0.0) for cmd in after[1 + hold_off:])
    assert np.all(np.isfinite(plant.raw_commands))
    d = diagnostics(controller, plant, executor)
    assert d["zero_effort_events.non_finite_effort"] == "1" and d["zero_effort_recoveries"] == "1"


# --- the sim ---------------------------------------------------------------------------------------

class AnsweringController(FakeController):
    """Answers each state with ``effort(k)`` at once."""

    def __init__(self, context, effort) -> None:
        super().__init__(context)
        self.effort = effort
        self.create_subscription(JointState, c.JOINT_STATES, self._answer, c.STATE_QOS)

    def _answer(self, msg: JointState) -> None:
        k = round((msg.header.stamp.sec * 1e9 + msg.header.stamp.nanosec) * RATE / 1e9)
        self.pub.publish(Float64MultiArray(data=list(self.effort(k))))


def _within_the_contract(states) -> bool:
    rule = VALUE_RULES["joint_state"]
    return all(rule.violation([*m.position, *m.velocity, *m.effort]) is None for m in states)


def test_the_sim_refuses_a_command_beyond_the_plants_limits():
    with ros_context(46) as context:
        sim = SimNode(context=context, parameter_overrides=[Parameter("duration_s", value=0.1)])
        ctl = AnsweringController(context, lambda k: (1e300, 0.0, 0.0) if k == 5 else (0.0, 150.0, 20.0))
        with executor_for(context, sim, ctl) as executor:
            assert spin_until(executor, lambda: sim.done.done(), timeout_s=30)
            assert sim.exit_code == 0 and sim.k == 100
            assert sim.rejects.counts == {"out_of_range": 1}
            assert list(ctl.states[6].effort) == [0.0, 0.0, 0.0]  # zero effort over that period instead
            assert _within_the_contract(ctl.states)


def test_a_sim_whose_leg_runs_away_ends_the_trial_instead_of_publishing_it(capfd):
    with ros_context(47) as context:
        sim = SimNode(context=context, parameter_overrides=[Parameter("duration_s", value=5.0)])
        ctl = AnsweringController(context, lambda k: (0.0, 0.0, 1e4))  # within the bound, every sample
        with executor_for(context, sim, ctl) as executor:
            assert spin_until(executor, lambda: sim.done.done(), timeout_s=60)
            assert sim.exit_code == 1 and sim.k < 5000
            assert _within_the_contract(ctl.states) and len(ctl.states) == sim.k
    assert "sim_node: error: the leg left the contract's bounds" in capfd.readouterr().err


# --- the reference node ----------------------------------------------------------------------------

def test_the_reference_node_does_not_follow_a_clock_from_the_future():
    with ros_context(48) as context:
        node = ReferenceNode(context=context)
        clock = Node("fake_clock", context=context)
        pub = clock.create_publisher(Clock, c.CLOCK, c.CLOCK_QOS)
        with executor_for(context, node, clock) as executor:
            assert spin_until(executor, lambda: pub.get_subscription_count() >= 1 and node.started)
            for k in range(0, 100, 10):
                pub.publish(clock_msg(k, RATE))
            assert spin_until(executor, lambda: node.newest_plant_k == 90)
            pub.publish(clock_msg(100_000, RATE))
            assert spin_until(executor, lambda: node.rejects.counts.get("future_stamp") == 1)
            spin_for(executor, 0.2)
            assert node.newest_plant_k == 90 and node.next_k <= 90 + node.config.lookahead + 1
            pub.publish(clock_msg(100, RATE))
            assert spin_until(executor, lambda: node.newest_plant_k == 100)


# --- through launch.sh -----------------------------------------------------------------------------

def launch(*args, timeout=300):
    env = {**os.environ, "PYTHON": sys.executable}
    return subprocess.run(["bash", str(LAUNCH), *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env=env, cwd=ROOT)


class Poisoner(Node):
    """Once the run is at sample 200: the probes' messages, among the real ones.

    It reads /joint_states and /grf (``listen``), and the launch's plant waits for it as one
    more reader (PLANT_EXTRA_READERS=1): sample 0 goes out only once it is matched, so it sees
    the run however slowly its discovery goes (a lockstep run is over in a fraction of a
    second). It listens only once the stack's readers have matched its probes' writers:
    the recorder's matching them is a discovery of its own, and once took longer than a
    whole composed run."""

    def __init__(self, context) -> None:
        super().__init__("poisoner", context=context)
        self.pub_grf = self.create_publisher(WrenchStamped, c.GRF, c.STATE_QOS)
        self.pub_state = self.create_publisher(JointState, c.JOINT_STATES, c.STATE_QOS)
        self.newest = -1

    def listen(self) -> None:
        self.create_subscription(JointState, c.JOINT_STATES, self._on_sample, c.STATE_QOS)
        self.create_subscription(WrenchStamped, c.GRF, self._on_sample, c.STATE_QOS)

    def _on_sample(self, msg) -> None:
        self.newest = max(self.newest, round((msg.header.stamp.sec * 1e9 + msg.header.stamp.nanosec) / 1e6))

    def matched(self, readers: int) -> bool:
        """Both probe writers matched with ``readers`` readers (once it listens, its own among
        them)."""
        return min(self.pub_grf.get_subscription_count(), self.pub_state.get_subscription_count()) >= readers

    def delivered(self, timeout_s: float) -> bool:
        """Every probe acknowledged by every reader its writer matched (the probes are
        reliable: a reader whose side of discovery came later asks for what it missed, and
        gets it only while the writer lives)."""
        wait = Duration(seconds=timeout_s)
        return all(pub.wait_for_all_acked(wait) for pub in (self.pub_grf, self.pub_state))

    def poison(self) -> None:
        """All at once: the run may be over soon after sample 200 (the recorder's history
        holds 1000 and the controller's input 16, so none displaces a real sample)."""
        for i in range(3):
            self.pub_grf.publish(grf_msg(self.newest + 100_000 + i, RATE, 10.0, 50.0))
        for _ in range(10):
            bad = joint_state_msg(self.newest + 1, RATE, np.zeros(6), np.zeros(3))
            bad.position = [0.0, 1.2, 0.3]
            bad.velocity = [0.0, 1e200, 0.0]
            self.pub_state.publish(bad)


@pytest.mark.processes
@pytest.mark.parametrize(("topology", "stack_readers"), [("distributed", 2), ("composed", 1)])
def test_the_probes_during_a_lockstep_run_leave_it_equal_to_the_offline_run(tmp_path, monkeypatch, topology,
                                                                            stack_readers):
    """Distributed, the controller reads the probes and rejects them; composed it reads no
    /joint_states or /grf (the loop hands it the plant's samples), so only the recorder
    (and the reference node, on /joint_states) sees them: either way the bag equals the
    offline run and the analysis drops the probes."""
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    bag = tmp_path / "bag"
    proc = subprocess.Popen(["bash", str(LAUNCH), "--duration", "2", "--domain-id", "49", "--bag", str(bag),
                             "--topology", topology],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                            env={**os.environ, "PYTHON": sys.executable, "PLANT_EXTRA_READERS": "1"})
    try:
        with ros_context(49) as context:
            poisoner = Poisoner(context)
            with executor_for(context, poisoner) as executor:
                # The stack's readers of /joint_states and /grf (the recorder, distributed the
                # controller too) match the probes' writers before the run starts (it waits
                # for the poisoner's readers): a probe sent before discovery reaches nobody.
                matched = spin_until(executor, lambda: poisoner.matched(stack_readers), timeout_s=120)
                readers = [pub.get_subscription_count() for pub in (poisoner.pub_grf, poisoner.pub_state)]
                assert matched, ("the stack's readers never matched the probes "
                                 f"(/grf, /joint_states: {readers})")
                poisoner.listen()
                assert spin_until(executor, lambda: poisoner.newest >= 200, timeout_s=120), \
                    f"the run never reached sample 200 (newest {poisoner.newest})"
                assert poisoner.matched(stack_readers + 1)
                poisoner.poison()
                assert poisoner.delivered(timeout_s=30), "the stack's readers never acknowledged the probes"
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stdout + stderr
    assert "Table II from the bag (2000 samples, 0 missing)" in stdout
    trial = analyse(open_bag(bag))
    assert trial.rejections.counts == {"/grf: future_stamp": 3, "/joint_states: out_of_range": 10}
    ctrl = trial.diagnostics[c.CONTROLLER_NODE]
    probes_met = int(ctrl.get("rejected.future_stamp", 0)) + int(ctrl.get("rejected.out_of_range", 0))
    assert probes_met >= 1 if topology == "distributed" else probes_met == 0
    assert ctrl["zero_effort_events"] == "0" and ctrl["final"] == "true"
    offline = simulate(settings=ClosedLoopSettings(duration_s=2.0))
    np.testing.assert_array_equal(trial.series["x"], offline.x)


@pytest.mark.processes
def test_a_run_whose_controller_zeroed_its_effort_fails_naming_why(tmp_path):
    params = tmp_path / "tight_watchdog.yaml"
    gains = yaml.safe_load((ROOT / "ros2_ws" / "config" / "paper_gains.yaml").read_text())
    gains["controller_node"]["ros__parameters"]["state_timeout_s"] = 1.0e-6  # tighter than any loop
    params.write_text(yaml.safe_dump(gains))
    # Distributed: composed, the loop answers each sample in the tick that read it, so no
    # state is ever older than the loop's own period and this watchdog has nothing to trip on.
    out = launch("--mode", "realtime", "--duration", "1", "--domain-id", "49", "--params", params,
                 "--bag", tmp_path / "bag", "--topology", "distributed")
    assert out.returncode == 1, out.stdout + out.stderr
    assert "the controller zeroed its effort" in out.stderr and "watchdog" in out.stderr
    assert "launch.sh: error: the leg was not under its controller throughout" in out.stderr

