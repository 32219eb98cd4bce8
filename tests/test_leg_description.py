"""leg_description: the URDF's joint tree, the TF rate rule, bad input and bad parameters.

ROS domain ids 165–166 are this file's.
"""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from tf2_msgs.msg import TFMessage

from leg_description.kinematics import JointTree, UrdfError, quaternion_from_rpy, rotate
from leg_description.names import ROBOT_DESCRIPTION, TF, TF_STATIC
from leg_description.node import LegDescriptionNode
from leg_description.session import DescriptionSession, TrialStart
from leg_description.urdf import JointLimits, leg_urdf
from stack_common import contract as c
from stack_common.conversions import joint_state_msg
from stack_common.diagnostics import values_from_status
from stack_common.plant_endpoints import create_plant_publishers
from stack_contract.samples import joint_state_cdr
from tests.ros_helpers import executor_for, ros_context, spin_until

URDF = leg_urdf()


# --- the joint tree (pure) -------------------------------------------------------------

def test_rpy_is_urdfs_fixed_axis_convention():
    """R = Rz(yaw) Ry(pitch) Rx(roll): x turned by yaw 90° points along y, by pitch 90° along −z."""
    x = (1, 0, 0)
    np.testing.assert_allclose(rotate(quaternion_from_rpy(0, 0, math.pi / 2), x), (0, 1, 0), atol=1e-15)
    np.testing.assert_allclose(rotate(quaternion_from_rpy(0, math.pi / 2, 0), x), (0, 0, -1), atol=1e-15)
    q = quaternion_from_rpy(0.3, -0.2, 0.5)
    rolled = rotate(quaternion_from_rpy(0.3, 0, 0), (1, 2, 3))
    stepwise = rotate(quaternion_from_rpy(0, 0, 0.5), rotate(quaternion_from_rpy(0, -0.2, 0), rolled))
    np.testing.assert_allclose(rotate(q, (1, 2, 3)), stepwise, atol=1e-14)


def test_thigh_angle_turns_the_thigh_down_as_the_paper_measures_it():
    """q2 = π/2: the thigh points straight down (z up), so the knee is l2 below the hip."""
    tree = JointTree(URDF)
    thigh = {t.child: t for t in tree.transforms([0.0, math.pi / 2, 0.0])}["thigh_link"]
    knee_in_hip = rotate(thigh.rotation, (0.425, 0.0, 0.0))
    np.testing.assert_allclose(knee_in_hip, (0.0, 0.0, -0.425), atol=1e-15)


def test_hip_vertical_positive_moves_the_hip_down():
    hip = JointTree(URDF).transforms([0.1, 0.0, 0.0])[0]
    assert hip.child == "hip_carriage" and hip.translation == pytest.approx((0.0, 0.0, -0.1))


@pytest.mark.parametrize("urdf, message", [
    ("not xml <", "not XML"),
    ("<robt name='x'/>", "root element is <robt>"),
    ("<robot name='x'><link name='a'/><joint name='j' type='screw'><parent link='a'/><child link='a'/>"
     "</joint></robot>", "type 'screw'"),
    ("<robot name='x'><link name='a'/><joint name='j' type='fixed'><parent link='a'/><child link='b'/>"
     "</joint></robot>", "link 'b', which is not defined"),
    ("<robot name='x'><link name='a'/><link name='b'/><joint name='j' type='revolute'><parent link='a'/>"
     "<child link='b'/><axis xyz='0 0 0'/></joint></robot>", "axis has zero length"),
    ("<robot name='x'><link name='a'/><link name='b'/><joint name='j' type='fixed'><parent link='a'/>"
     "<child link='b'/><origin xyz='0 nan 0'/></joint></robot>", "not three finite numbers"),
    ("<robot name='x'><link name='a'/><link name='b'/></robot>", "one root"),
])
def test_a_bad_description_is_refused_naming_the_problem(urdf, message):
    with pytest.raises(UrdfError, match=message):
        JointTree(urdf)


def test_a_description_without_the_stacks_joints_is_refused():
    other = URDF.replace('name="knee"', 'name="ankle"')
    with pytest.raises(UrdfError, match=r"moving joints are \['hip_vertical', 'thigh', 'ankle'\]"):
        DescriptionSession(other, 20.0)


@pytest.mark.parametrize("bad", [0.0, -5.0, float("nan"), float("inf")])
def test_publish_frequency_must_be_positive(bad):
    with pytest.raises(ValueError, match="publish_frequency"):
        DescriptionSession(URDF, bad)


def test_joint_limits_refuse_an_empty_range():
    with pytest.raises(ValueError, match="thigh lower"):
        JointLimits(lower=(-0.5, 2.0, -0.5), upper=(0.5, 1.0, 2.8))


# --- the TF rate rule (pure) -------------------------------------------------------------

def test_tf_is_published_at_most_publish_frequency_per_second_of_stamp_time():
    session = DescriptionSession(URDF, 20.0)
    published = [k for k in range(1000) if session.on_joint_state(k * 10**6, [0.0, 1.0, 0.5]) is not None]
    assert published == list(range(0, 1000, 50))  # 1 s of 1 kHz states at 20 Hz
    assert session.skipped == 980


def test_a_stamp_that_goes_back_starts_anew():
    session = DescriptionSession(URDF, 20.0)
    assert session.on_joint_state(5 * 10**9, [0.0, 1.0, 0.5]) is not None
    assert session.on_joint_state(5 * 10**9 + 1000, [0.0, 1.0, 0.5]) is None
    assert session.on_joint_state(0, [0.0, 1.0, 0.5]) is not None  # the plant restarted


def test_the_trial_start_is_the_first_clock_after_sample_0s():
    trial = TrialStart()
    assert [trial.clock(ns) for ns in (0, 0, 10_000_000, 20_000_000)] == [False, False, True, False]
    joined_late = TrialStart()  # an observer that missed sample 0's /clock
    assert [joined_late.clock(ns) for ns in (30_000_000, 40_000_000)] == [False, True]


# --- the node ----------------------------------------------------------------------------

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


@pytest.fixture(scope="module")
def graph():
    with ros_context(165) as context:
        node = LegDescriptionNode(context=context)  # robot_state_publisher's 20 Hz
        probe = Node("probe", context=context)
        pub_state, *_ = create_plant_publishers(probe)
        got = {"tf": [], "static": [], "description": [], "diag": []}
        probe.create_subscription(TFMessage, TF, got["tf"].append, 100)
        probe.create_subscription(TFMessage, TF_STATIC, got["static"].append, LATCHED)
        probe.create_subscription(String, ROBOT_DESCRIPTION, got["description"].append, LATCHED)
        probe.create_subscription(DiagnosticArray, c.DIAGNOSTICS, got["diag"].append, 10)
        with executor_for(context, node, probe) as executor:
            assert spin_until(executor, lambda: pub_state.get_subscription_count() == 1 and got["static"]
                              and got["description"], 10)
            yield executor, pub_state, got, node


def test_the_urdf_and_static_frames_are_latched(graph):
    _, _, got, _ = graph
    assert got["description"][0].data == URDF
    frames = {(t.header.frame_id, t.child_frame_id) for t in got["static"][0].transforms}
    assert frames == {("shank_link", "foot_sole"), ("base_link", "treadmill")}


def test_tf_follows_joint_states_at_20_hz_of_their_time_and_bad_ones_are_counted(graph):
    executor, pub_state, got, node = graph
    sent = 0

    def send(data: bytes) -> None:
        # One at a time: best effort, keep last 1 is meant to drop states when the node is behind.
        nonlocal sent
        pub_state.publish(data)
        sent += 1
        assert spin_until(executor, lambda: node.received + node.rejects.total == sent, 5)

    for k in range(200):
        send(joint_state_cdr(k, 1000.0, [0.01, 1.0 + k * 1e-3, 0.5, 0, 0, 0], [0] * 3))
        if k == 3:
            send(b"\x00\x01\x00\x00" + bytes(8))  # a header cut short
        if k == 7:
            send(joint_state_cdr(k, 1000.0, [0, 1, float("nan"), 0, 0, 0], [0] * 3))
    assert spin_until(executor, lambda: len(got["tf"]) == 4, 5)
    stamps = [t.transforms[0].header.stamp.nanosec for t in got["tf"]]
    assert stamps == [0, 50_000_000, 100_000_000, 150_000_000]
    thigh = got["tf"][1].transforms[1]
    assert thigh.child_frame_id == "thigh_link"
    assert 2 * math.atan2(thigh.transform.rotation.y, thigh.transform.rotation.w) == pytest.approx(1.05)
    assert spin_until(executor, lambda: any(
        values_from_status(d.status[0]).get("rejected_total") == "2" for d in got["diag"]), 5)
    values = values_from_status(got["diag"][-1].status[0])
    assert values["rejected.malformed"] == "1" and values["rejected.non_finite"] == "1"
    assert values["tf_published"] == "4" and values["joint_states_received"] == "200"


@pytest.mark.processes
@pytest.mark.parametrize("args, message", [
    (["-p", "publish_frequency:=0.0"], "publish_frequency must satisfy 0 < value <= 10000 Hz"),
    (["-p", "publish_frequency:=fast"], "publish_frequency must be a number"),
    (["-p", "robot_description:=<robot name='x'/>"], "robot_description"),
    (["-p", "start_on_clock:=3"], "start_on_clock must be true or false"),
])
def test_bad_parameters_exit_2_naming_them(args, message):
    out = subprocess.run([sys.executable, "-m", "leg_description", "--ros-args", *args],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out.stdout + out.stderr
    assert message in out.stderr and "Traceback" not in out.stderr


@pytest.mark.processes
def test_live_view_refuses_a_bad_port_with_exit_2():
    out = subprocess.run([sys.executable, "-m", "live_view", "--ros-args", "-p", "port:=70000"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "port must satisfy 0 <= value <= 65535" in out.stderr
    assert "Traceback" not in out.stderr


@pytest.mark.processes
def test_leg_description_urdf_cli_writes_the_shipped_file(tmp_path):
    out = tmp_path / "leg.urdf"
    subprocess.run([sys.executable, "-m", "leg_description.urdf", "--out", str(out)], check=True, timeout=60)
    assert out.read_text() == URDF
    bad = subprocess.run([sys.executable, "-m", "leg_description.urdf", "--scale", "-1"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--scale" in bad.stderr


def test_every_observer_parameter_is_typed_read_only_with_its_range():
    from rcl_interfaces.msg import ParameterType

    from live_view.node import LiveViewNode
    from stack_common.parameters import RCLPY_PARAMETERS

    with ros_context(166) as context:
        nodes = [LegDescriptionNode(context=context),
                 LiveViewNode(context=context, parameter_overrides=[Parameter("port", value=0)])]
        try:
            for node in nodes:
                names = [n for n in node.list_parameters([], 0).names if n not in RCLPY_PARAMETERS]
                assert len(names) >= 4, node.get_name()
                for name, d in zip(names, node.describe_parameters(names), strict=True):
                    where = f"{node.get_name()}.{name}"
                    assert d.read_only and not d.dynamic_typing and d.description, where
                    if d.type in (ParameterType.PARAMETER_DOUBLE, ParameterType.PARAMETER_INTEGER):
                        assert d.floating_point_range or d.integer_range, where
            frequency = nodes[0].describe_parameters(["publish_frequency"])[0]
            assert frequency.floating_point_range[0].to_value == 10000.0 and "[Hz]" in frequency.description
            refused = nodes[1].set_parameters([Parameter("max_rate_hz", value=10.0)])[0]
            assert not refused.successful and "read-only" in refused.reason
        finally:
            for node in nodes:
                node.destroy_node()


def test_in_a_namespace_the_description_and_tf_move_with_the_leg():
    with ros_context(166, ["--ros-args", "-r", "__ns:=/leg1"]) as context:
        node = LegDescriptionNode(context=context)
        probe = Node("probe", context=context, use_global_arguments=False)
        try:
            assert node.pub_tf.topic_name == "/leg1/tf"
            assert node.pub_static.topic_name == "/leg1/tf_static"
            assert node.pub_description.topic_name == "/leg1/robot_description"
            pub_state = probe.create_publisher(JointState, "/leg1/joint_states", c.STATE_QOS)
            got = []
            probe.create_subscription(TFMessage, "/leg1/tf", got.append, 10)
            with executor_for(context, node, probe) as executor:
                assert spin_until(executor, lambda: pub_state.get_subscription_count() == 1, 10)
                state = np.array([0.01, 1.0, 0.5, 0, 0, 0])
                pub_state.publish(joint_state_msg(0, 1000.0, state, np.zeros(3)))
                assert spin_until(executor, lambda: got, 5)
            children = [t.child_frame_id for t in got[0].transforms]
            assert children == ["hip_carriage", "thigh_link", "shank_link"]
        finally:
            probe.destroy_node()
            node.destroy_node()


def test_interfaces_md_lists_the_observers_parameters_as_declared():
    from pathlib import Path

    from leg_description.params import observer_specs
    from stack_common.parameters import markdown_table

    text = (Path(__file__).resolve().parent.parent / "ros2_ws" / "INTERFACES.md").read_text()
    block = text.split("<!-- observer parameters: python -m leg_description.params -->\n")[1]
    assert block.split("\n<!-- end observer parameters -->")[0] == markdown_table(observer_specs())
