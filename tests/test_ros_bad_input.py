"""The controller node against bad input, in-process: every malformed or untimely
message is rejected, counted and reported on /diagnostics, and no command is ever
non-finite or beyond ``effort_limit``; no valid state for ``state_timeout_s`` gives
zero effort; invalid parameter sets are refused with the reason, old values kept.

The test node plays plant and reference. ROS domain ids 25–29 are this file's.
The tests on the ``rig`` fixture are one sequence on one controller, in the file's order:
each starts from the counts and samples the ones before it left (run the file whole, not
one such test alone with ``-k``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from rclpy.parameter import Parameter
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from controller_node.node import ControllerNode
from stack_common.conversions import grf_msg, joint_state_msg
from tests.ros_helpers import RATE, FakeController, FakePlant, executor_for, ros_context, spin_for, spin_until

TIMEOUT_S = 1.0


@pytest.fixture(scope="module")
def rig():
    with ros_context(25) as context:
        controller = ControllerNode(context=context, parameter_overrides=[
            Parameter("state_timeout_s", value=TIMEOUT_S), Parameter("reference_timeout_s", value=TIMEOUT_S),
            Parameter("max_state_age_s", value=0.05)])
        plant = FakePlant(context)
        with executor_for(context, controller, plant) as executor:
            assert spin_until(executor, lambda: plant.matched_with(controller))
            plant.references(0, 400)
            yield controller, plant, executor


def settle(executor, seconds: float = 0.15) -> None:
    spin_for(executor, seconds)


def rejected(controller, reason: str) -> int:
    return controller.rejects.counts.get(reason, 0)


def test_valid_state_is_answered(rig):
    controller, plant, executor = rig
    plant.state(0)
    assert spin_until(executor, lambda: len(plant.commands) == 1)
    assert controller.session.last_answered == 0
    assert np.all(np.isfinite(plant.commands[0]))


@pytest.mark.parametrize(("changes", "reason"), [
    ({"position": [0.0, math.nan, 0.1]}, "non_finite"),
    ({"velocity": [0.0, math.inf, 0.1]}, "non_finite"),
    ({"effort": [0.0, -math.inf, 0.0]}, "non_finite"),
    ({"position": [0.0, 1.0]}, "wrong_length"),
    ({"velocity": [0.0, 1.0, 2.0, 3.0]}, "wrong_length"),
    ({"name": ["hip_vertical", "thigh", "ankle"]}, "unknown_joint"),
    ({"name": ["hip_vertical", "thigh"], "position": [0.0, 1.0], "velocity": [0.0, 0.0],
      "effort": [0.0, 0.0]}, "missing_joint"),
    ({"name": ["thigh", "thigh", "knee"]}, "duplicate_joint"),
])
def test_malformed_states_are_rejected_and_counted(rig, changes, reason):
    controller, plant, executor = rig
    before, steps = rejected(controller, reason), controller.session.controller.steps
    plant.state(1, msg=plant.bad_state(1, **changes))
    assert spin_until(executor, lambda: rejected(controller, reason) == before + 1)
    settle(executor)
    assert controller.session.controller.steps == steps  # a rejected state is never stepped
    assert controller.session.last_answered == 0


def test_bytes_that_are_no_joint_state_are_rejected_as_malformed(rig):
    controller, plant, executor = rig
    steps = controller.session.controller.steps
    good = serialize_message(plant.bad_state(1))
    truncated, unknown_encapsulation = good[:30], b"\x00\x07" + good[2:]
    for n, data in enumerate((truncated, unknown_encapsulation), start=1):
        plant.pub_state.publish(data)
        assert spin_until(executor, lambda n=n: rejected(controller, "malformed") == n)
    settle(executor)
    assert controller.session.controller.steps == steps


def test_joints_matched_by_name_not_position(rig):
    controller, plant, executor = rig
    x = plant.gait.sample(2 / RATE)[:6]
    msg = JointState(name=["knee", "hip_vertical", "thigh"], position=[x[2], x[0], x[1]],
                     velocity=[x[5], x[3], x[4]], effort=[])
    msg.header.stamp = joint_state_msg(2, RATE, x, np.zeros(3)).header.stamp
    n = len(plant.commands)
    plant.state(2, msg=msg)
    assert spin_until(executor, lambda: len(plant.commands) == n + 1)
    assert controller.session.last_answered == 2


def test_duplicate_state_resends_without_stepping(rig):
    controller, plant, executor = rig
    steps, n = controller.session.controller.steps, len(plant.commands)
    plant.state(2)
    assert spin_until(executor, lambda: len(plant.commands) == n + 1)
    np.testing.assert_array_equal(plant.commands[-1], plant.commands[-2])
    assert controller.session.controller.steps == steps and controller.counters.duplicates == 1


def test_out_of_order_and_stale_states_are_rejected(rig):
    controller, plant, executor = rig
    steps = controller.session.controller.steps
    plant.state(1)
    assert spin_until(executor, lambda: rejected(controller, "out_of_order") == 1)
    # The plant's clock may have moved on by the wall time since its newest state (0.3 s):
    # a GRF 0.2 s ahead is within the bound, and the newest stamp is now 0.2 s.
    settle(executor, 0.3)
    plant.pub_grf.publish(grf_msg(200, RATE, 10.0, 50.0))
    settle(executor, 0.05)
    plant.state(3)  # 0.197 s older than the newest stamp
    assert spin_until(executor, lambda: rejected(controller, "stale") == 1)
    settle(executor)
    assert controller.session.controller.steps == steps


def test_state_without_grf_is_rejected_when_superseded(rig):
    controller, plant, executor = rig
    n = len(plant.commands)
    plant.state(201, grf=False)
    settle(executor, 0.05)
    plant.state(202)
    assert spin_until(executor, lambda: len(plant.commands) == n + 1)
    assert rejected(controller, "missing_grf") == 1
    assert controller.session.last_answered == 202


def test_non_finite_grf_is_rejected(rig):
    controller, plant, executor = rig
    msg = grf_msg(203, RATE, 10.0, 50.0)
    msg.wrench.force.z = math.nan
    plant.pub_grf.publish(msg)
    assert spin_until(executor, lambda: rejected(controller, "non_finite") >= 4)


def test_no_valid_state_gives_zero_effort_and_says_so(rig):
    controller, plant, executor = rig
    n = len(plant.commands)
    assert spin_until(executor, lambda: len(plant.commands) > n, timeout_s=3 * TIMEOUT_S + 1)
    np.testing.assert_array_equal(plant.commands[-1], np.zeros(3))
    assert spin_until(executor, lambda: plant.diagnostics.get("zero_effort") == "true", timeout_s=2)
    assert "no valid state" in plant.diagnostics["message"]


def test_diagnostics_report_rejections_by_reason(rig):
    controller, plant, executor = rig
    total = controller.rejects.total
    assert spin_until(executor, lambda: plant.diagnostics.get("rejected_total") == str(total), timeout_s=2)
    for reason in ("non_finite", "wrong_length", "unknown_joint", "missing_joint", "stale",
                   "out_of_order", "missing_grf"):
        assert int(plant.diagnostics[f"rejected.{reason}"]) >= 1, reason


def test_invalid_parameter_sets_are_refused_keeping_old_values(rig):
    controller, _, _ = rig
    old_kd = list(controller.get_parameter("Kd").value)
    for name, value, words in [("Kd", [-1.0, 117.0, 103.0], "Kd"), ("mu", [0.01] * 7, "mu"),
                               ("phi", [0.5, math.nan, 0.5], "phi"),
                               ("effort_limit", [100.0, -1.0, 100.0], "effort_limit"),
                               ("state_timeout_s", 0.0, "state_timeout_s"),
                               ("impedance_mass", [10.0, 0.0, 10.0], "mass")]:
        result = controller.set_parameters([Parameter(name, value=value)])[0]
        assert not result.successful, name
        assert words in result.reason, result.reason
    assert list(controller.get_parameter("Kd").value) == old_kd
    assert controller.session.params.gains.Kd == tuple(old_kd)


def test_valid_parameter_set_applies_and_limits_the_effort(rig):
    controller, plant, executor = rig
    p_hat = controller.session.controller.p_hat.copy()
    result = controller.set_parameters([Parameter("effort_limit", value=[1.0, 1.0, 1.0]),
                                        Parameter("Kd", value=[90.0, 110.0, 100.0])])
    assert all(r.successful for r in result)
    assert controller.session.params.gains.Kd == (90.0, 110.0, 100.0)
    np.testing.assert_array_equal(controller.session.controller.p_hat, p_hat)  # state kept
    # The tests before gave the watchdog its zero effort, with rejected states in it: zero
    # effort for hold_off_samples valid samples in a row, then the controller's effort again.
    n = len(plant.commands)
    for k in range(300, 301 + controller.session.hold_off_samples):
        plant.state(k)
        assert spin_until(executor, lambda k=k: controller.session.last_answered == k)
    assert spin_until(executor, lambda: any(np.any(cmd != 0.0) for cmd in plant.commands[n:]))
    assert all(np.all(np.abs(cmd) <= 1.0) for cmd in plant.commands[n:])
    assert controller.session.clamped_samples >= 1 and controller.session.recoveries == 1


def test_every_command_was_finite_and_within_the_limit(rig):
    _, plant, _ = rig
    data = np.array(plant.raw_commands)
    assert data.shape[1] == 3 and np.all(np.isfinite(data)) and np.all(np.abs(data) <= 1e4)


def test_sim_rejects_a_bad_command_and_applies_zero_effort():
    from sim_node.node import SimNode

    with ros_context(26) as context:
        sim = SimNode(context=context, parameter_overrides=[Parameter("duration_s", value=0.01)])
        ctl = FakeController(context)
        with executor_for(context, sim, ctl) as executor:
            assert spin_until(executor, lambda: len(ctl.states) == 1)
            ctl.pub.publish(Float64MultiArray(data=[1.0, math.nan, 2.0]))
            assert spin_until(executor, lambda: len(ctl.states) == 2)
            ctl.pub.publish(Float64MultiArray(data=[1.0, 2.0]))
            assert spin_until(executor, lambda: len(ctl.states) == 3)
            ctl.pub.publish(serialize_message(Float64MultiArray(data=[1.0, 2.0, 3.0]))[:-9])
            assert spin_until(executor, lambda: len(ctl.states) == 4)
            ctl.pub.publish(Float64MultiArray(data=[5.0, 6.0, 7.0]))
            assert spin_until(executor, lambda: len(ctl.states) == 5)
            assert sim.rejects.counts["non_finite"] == 1 and sim.rejects.counts["wrong_length"] == 1
            assert sim.rejects.counts["malformed"] == 1
            assert list(ctl.states[1].effort) == [0.0, 0.0, 0.0]  # zero effort applied instead
            assert list(ctl.states[2].effort) == [0.0, 0.0, 0.0]
            assert list(ctl.states[3].effort) == [0.0, 0.0, 0.0]
            assert list(ctl.states[4].effort) == [5.0, 6.0, 7.0]
            result = sim.set_parameters([Parameter("scale", value=1.3)])[0]
            assert not result.successful and "read-only" in result.reason
            assert sim.get_parameter("scale").value == 1.0
