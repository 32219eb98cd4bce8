"""Every parameter of every node has a typed descriptor built from the core's ranges, and a
runtime set out of the physical range, non-finite, of the wrong type or of a read-only
parameter is refused with the reason, nothing applied (the probe that once set
effort_limit 1e300, Kd 1e12 and rate_hz 500 mid-run and saw efforts of 8.2e17).

ROS domain ids 80–84 are this file's.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from geometry_msgs.msg import WrenchStamped
from rcl_interfaces.msg import ParameterType
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from trajectory_msgs.msg import JointTrajectory

from controller_node.node import ControllerNode
from hardware_bridge.hold import HoldPosture
from hardware_bridge.node import HardwareBridge
from hardware_bridge.safety import SafetyConfig
from prosthesis_core.bounds import RATE_HZ, bound_of
from prosthesis_core.gains_file import PARAMETER_BOUNDS
from prosthesis_core.gait import load_gait
from prosthesis_core.params import LegParams
from recorder.node import RecorderNode
from reference_node.node import ReferenceNode
from sim_node.node import SimNode
from stack_common import contract as c
from stack_common.conversions import command_from_msg, grf_msg, joint_state_msg, reference_msg
from stack_common.parameters import RCLPY_PARAMETERS
from tests.ros_helpers import executor_for, ros_context, spin_until

ROOT = Path(__file__).resolve().parent.parent
RATE = 1000.0
NUMERIC = (ParameterType.PARAMETER_DOUBLE, ParameterType.PARAMETER_INTEGER,
           ParameterType.PARAMETER_DOUBLE_ARRAY)


def every_node(context, tmp_path):
    return [SimNode(context=context), ControllerNode(context=context), ReferenceNode(context=context),
            RecorderNode(context=context, parameter_overrides=[Parameter("bag", value=str(tmp_path / "b"))]),
            HardwareBridge(context=context, parameter_overrides=[Parameter("rig_port", value=9)]),
            HoldPosture(context=context)]


def descriptors(node: Node) -> dict:
    names = [n for n in node.list_parameters([], 0).names if n not in RCLPY_PARAMETERS]
    return dict(zip(names, node.describe_parameters(names), strict=True))


def test_every_parameter_of_every_node_has_a_typed_descriptor_with_its_range(tmp_path):
    with ros_context(80) as context:
        nodes = every_node(context, tmp_path)
        try:
            for node in nodes:
                found = descriptors(node)
                assert len(found) >= 3, node.get_name()
                for name, d in found.items():
                    where = f"{node.get_name()}.{name}"
                    assert not d.dynamic_typing and d.type != ParameterType.PARAMETER_NOT_SET, where
                    assert d.description, where
                    if d.type in NUMERIC:
                        assert d.floating_point_range or d.integer_range, where
                        assert "value <=" in d.additional_constraints, where
        finally:
            for node in nodes:
                node.destroy_node()


def test_the_descriptors_ranges_are_the_cores(tmp_path):
    with ros_context(80) as context:
        nodes = every_node(context, tmp_path)
        try:
            sim, controller, bridge = descriptors(nodes[0]), descriptors(nodes[1]), descriptors(nodes[4])
            for name, bound in PARAMETER_BOUNDS.items():
                r = controller[name].floating_point_range[0]
                assert (r.from_value, r.to_value) == (bound.low, bound.high), name
                assert bound.unit in controller[name].description, name
            m1 = sim["leg.m1"].floating_point_range[0]
            assert (m1.from_value, m1.to_value) == (0.0, bound_of(LegParams, "m1").high)
            assert sim["rate_hz"].floating_point_range[0].to_value == RATE_HZ.high
            watchdog = bridge["safety.watchdog_s"].floating_point_range[0]
            assert watchdog.to_value == bound_of(SafetyConfig, "watchdog_s").high
            assert sim["substeps"].integer_range[0].to_value == 1000
            assert sim["mode"].type == ParameterType.PARAMETER_STRING and "lockstep" in \
                sim["mode"].additional_constraints
            read_only = {name for name, d in controller.items() if d.read_only}
            assert read_only == {"rate_hz", "wait_for_subscribers", "watchdog_period_s", "fifo_priority",
                                 "startup_timeout_s", "input_depth", "start_lookahead"}
            assert all(d.read_only for d in sim.values()) and all(d.read_only for d in bridge.values())
        finally:
            for node in nodes:
                node.destroy_node()


class Plant(Node):
    """Plays plant and reference for the controller."""

    def __init__(self, context) -> None:
        super().__init__("probe_plant", context=context)
        self.pub_state = self.create_publisher(JointState, c.JOINT_STATES, c.STATE_QOS)
        self.pub_grf = self.create_publisher(WrenchStamped, c.GRF, c.STATE_QOS)
        self.pub_ref = self.create_publisher(JointTrajectory, c.REFERENCE, c.REFERENCE_QOS)
        self.commands: list[np.ndarray] = []
        self.create_subscription(Float64MultiArray, c.COMMANDS, lambda m: self.commands.append(
            command_from_msg(m)), c.COMMAND_QOS)
        self.gait = load_gait()

    def sample(self, k: int, dq_offset: float = 0.0) -> None:
        x = self.gait.sample(k / RATE)[:6].copy()
        x[3:] += dq_offset
        self.pub_ref.publish(reference_msg(k, RATE, self.gait.sample(k / RATE)))
        self.pub_grf.publish(grf_msg(k, RATE, 10.0, 50.0))
        self.pub_state.publish(joint_state_msg(k, RATE, x, np.zeros(3)))


@pytest.fixture(scope="module")
def loop():
    with ros_context(81) as context:
        controller = ControllerNode(context=context, parameter_overrides=[
            Parameter("state_timeout_s", value=2.0), Parameter("reference_timeout_s", value=2.0)])
        plant = Plant(context)
        with executor_for(context, controller, plant) as executor:
            assert spin_until(executor, lambda: controller.pub_cmd.get_subscription_count() >= 1
                              and plant.pub_state.get_subscription_count() >= 1
                              and plant.pub_ref.get_subscription_count() >= 1)
            yield controller, plant, executor


PROBES = [  # (parameter, value, words in the reason)
    ("effort_limit", [1e300, 1e300, 1e300], "effort_limit[0] must satisfy 0 < value <= 10000"),
    ("Kd", [1e12, 1e12, 1e12], "Kd[0] must satisfy 0 < value <= 10000"),
    ("rate_hz", 500.0, "read-only"),
    ("Kd", [math.nan, 117.0, 103.0], "Kd[0] must be finite"),
    ("effort_limit", [math.inf, 1.0, 1.0], "effort_limit[0] must be finite"),
    ("lambda", [100.0, -1.0, 100.0], "lambda[1] must satisfy"),
    ("mu", [0.01] * 7, "mu must have 8 entries"),
    ("state_timeout_s", 1e9, "state_timeout_s out of range Min: 0.0, Max: 10.0"),  # rclpy checks scalars
    ("state_timeout_s", 0.0, "state_timeout_s must satisfy 0 < value <= 10 s"),
    ("Kd", [True, True, True], "Wrong parameter type"),
    ("Kd", "100", "Wrong parameter type"),
    ("fifo_priority", 99, "read-only"),
]


@pytest.mark.parametrize("name, value, words", PROBES)
def test_a_runtime_set_beyond_the_rules_is_refused_with_the_reason(loop, name, value, words):
    controller, _, _ = loop
    before = controller.session.params
    old = controller.get_parameter(name).value
    result = controller.set_parameters([Parameter(name, value=value)])[0]
    assert not result.successful and words in result.reason, result.reason
    assert controller.session.params is before  # nothing applied
    assert controller.get_parameter(name).value == old or np.array_equal(
        controller.get_parameter(name).value, old)


def test_integers_set_for_a_double_parameter_are_the_same_numbers(loop):
    controller, _, _ = loop
    result = controller.set_parameters([Parameter("Kd", value=[89, 117, 103])])[0]
    assert result.successful, result.reason
    assert controller.get_parameter("Kd").type_ == Parameter.Type.DOUBLE_ARRAY
    assert controller.session.params.gains.Kd == (89.0, 117.0, 103.0)
    assert controller.set_parameters([Parameter("state_timeout_s", value=2)])[0].successful
    assert controller.session.params.node["state_timeout_s"] == 2.0


def test_after_the_probes_every_effort_stays_within_the_limit(loop):
    controller, plant, executor = loop
    for name, value, _ in PROBES:
        assert not controller.set_parameters([Parameter(name, value=value)])[0].successful
    limit = np.array(controller.session.params.node["effort_limit"])
    assert np.all(limit == 1e4)
    for k in range(60):  # a leg moving fast: the efforts the probe once saw were 8.2e17
        n = len(plant.commands)
        plant.sample(k, dq_offset=15.0)  # within the contract's 20 m/s
        assert spin_until(executor, lambda n=n: len(plant.commands) > n)
    efforts = np.array(plant.commands)
    assert np.all(np.isfinite(efforts)) and np.all(np.abs(efforts) <= limit)


def test_a_parameter_file_with_booleans_for_gains_exits_2_naming_the_key(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("controller_node:\n  ros__parameters:\n    Kd: [true, true, true]\n")
    out = subprocess.run([sys.executable, "-m", "controller_node", "--ros-args", "--params-file", str(path)],
                         capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert out.returncode == 2, out.stdout + out.stderr
    assert "Kd[0] must be a number" in out.stderr and "Traceback" not in out.stderr


@pytest.mark.parametrize("override, words", [
    (Parameter("substeps", value=10**8), "substeps must satisfy 1 <= value <= 1000"),
    (Parameter("scale", value=1e6), "scale must satisfy 0.1 <= value <= 10"),
    (Parameter("leg.m1", value=40597.0), "leg.m1 must satisfy 0 < value <= 1000 kg"),
    (Parameter("rate_hz", value=1e12), "rate_hz must satisfy 1 <= value <= 10000 Hz"),
    (Parameter("mode", value="fast"), "mode must be one of lockstep, realtime"),
    (Parameter("duration_s", value=True), "duration_s must be a number"),
])
def test_a_start_up_value_beyond_the_rules_is_refused_naming_it(override, words):
    with ros_context(82) as context, pytest.raises(ValueError, match=words.replace("(", r"\(")):
        SimNode(context=context, parameter_overrides=[override])


def test_the_parameter_table_of_interfaces_md_is_the_codes():
    from stack_common.parameters import markdown_table, stack_specs

    text = (ROOT / "ros2_ws" / "INTERFACES.md").read_text()
    block = text.split("<!-- parameters: python -m stack_common.parameters -->\n")[1]
    assert block.split("\n<!-- end parameters -->")[0] == markdown_table(stack_specs())


@pytest.mark.parametrize("args, words", [
    (["--scale", "1e6"], "--scale must satisfy 0.1 <= value <= 10"),
    (["--duration", "1e9"], "--duration must satisfy 0 <= value <= 86400 s"),
])
def test_launch_checks_duration_and_scale_against_the_sims_ranges_before_starting(tmp_path, args, words):
    launch = ROOT / "ros2_ws" / "launch.sh"
    out = subprocess.run(["bash", str(launch), *args, "--bag", str(tmp_path / "never")],
                         capture_output=True, text=True, timeout=60, cwd=ROOT,
                         env={**os.environ, "PYTHON": sys.executable})
    assert out.returncode == 2 and words in out.stderr, out.stderr
    assert not (tmp_path / "never").exists()
