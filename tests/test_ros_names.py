"""Standard names: topics resolved in the node's namespace (the root by default), helper nodes
named after their owner, sim time from the namespace's own clock; two lockstep legs in
/leg1 and /leg2 of one graph, each bag and summary holding its own leg only.

ROS domain ids 90–94 are this file's.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock

from analysis.bag import open_bag
from analysis.trial import analyse
from controller_node.node import ControllerNode
from prosthesis_core.closed_loop import ClosedLoopSettings, simulate
from prosthesis_core.gains_file import load_parameters
from recorder.node import RecorderNode
from recorder.summary import summary
from sim_node.node import SimNode
from stack_common import contract as c
from stack_contract.names import bag_namespace, namespace_of, relative, resolve, root_name
from tests.ros_helpers import executor_for, ros_context, spin_until

ROOT = Path(__file__).resolve().parent.parent
LAUNCH = ROOT / "ros2_ws" / "launch.sh"
ENV = {**os.environ, "PYTHON": sys.executable}


def test_relative_names_resolve_in_the_namespace_and_at_the_root_by_default():
    assert resolve(c.JOINT_STATES) == "/joint_states" and resolve(c.COMMANDS) == "/effort_controller/commands"
    assert resolve(c.CONTROLLER_STATE, "/leg1") == "/leg1/controller/state"
    assert resolve(c.CLOCK, "/lab/leg2/") == "/lab/leg2/clock"
    assert all(not name.startswith("/") for name in c.STACK_TOPICS)
    assert relative("/effort_controller/commands") == c.COMMANDS


def test_a_bags_namespace_is_found_from_its_stack_topics():
    assert namespace_of("/leg1/effort_controller/commands") == "/leg1"
    assert namespace_of("/grf") == "/" and namespace_of("/rosout") is None
    assert bag_namespace(["/a/b/joint_states", "/a/b/clock", "/rosout"]) == "/a/b"
    assert bag_namespace(["/joint_states"]) == "/" and bag_namespace([]) == "/"
    with pytest.raises(ValueError, match="/leg1, /leg2"):
        bag_namespace(["/leg1/joint_states", "/leg2/joint_states"])
    assert root_name("/leg1/controller/state", "/leg1") == "/controller/state"
    assert root_name("/rosout", "/leg1") == "/rosout"


def _graph(node: Node, name: str, namespace: str) -> set[str]:
    """The topics a node publishes or subscribes, but rclpy's own (/rosout, /parameter_events)."""
    pubs = node.get_publisher_names_and_types_by_node(name, namespace)
    subs = node.get_subscriber_names_and_types_by_node(name, namespace)
    return {topic for topic, _ in pubs + subs} - {"/rosout", "/parameter_events"}


def test_a_namespace_remap_moves_every_topic_and_the_helper_node(tmp_path):
    args = ["--ros-args", "-r", "__ns:=/leg1"]
    with ros_context(90, args) as context:
        bag = Parameter("bag", value=str(tmp_path / "b"))
        nodes = [ControllerNode(context=context), RecorderNode(context=context, parameter_overrides=[bag])]
        watcher = Node("watcher", context=context, namespace="/", use_global_arguments=False)
        with executor_for(context, *nodes, watcher) as executor:
            assert spin_until(executor, lambda: ("controller_node_intake", "/leg1")
                              in watcher.get_node_names_and_namespaces())
            controller = _graph(watcher, "controller_node", "/leg1")
            intake = _graph(watcher, "controller_node_intake", "/leg1")
            assert {"/leg1/joint_states", "/leg1/grf", "/leg1/effort_controller/commands",
                    "/leg1/controller/state", "/leg1/diagnostics"} <= controller
            assert intake == {"/leg1/reference"}
            recorded = _graph(watcher, "recorder_intake", "/leg1")
            assert recorded == {resolve(t, "/leg1") for t in c.STACK_TOPICS}
            root = ("/joint_states", "/reference", "/clock")
            assert not any(t.startswith(root) for t in controller | recorded)


def test_a_node_name_remap_names_the_helper_after_it_without_a_duplicate():
    args = ["--ros-args", "-r", "__node:=left_controller"]
    with ros_context(91, args) as context:
        controller = ControllerNode(context=context)
        watcher = Node("watcher", context=context, use_global_arguments=False)
        with executor_for(context, controller, watcher) as executor:
            assert controller.get_name() == "left_controller"
            assert spin_until(executor, lambda: ("left_controller_intake", "/")
                              in watcher.get_node_names_and_namespaces())
            names = [n for n, _ in watcher.get_node_names_and_namespaces()]
            assert names.count("left_controller") == 1 and "controller_node_intake" not in names
            assert _graph(watcher, "left_controller_intake", "/") == {"/reference"}


def test_a_topic_remap_of_the_owner_applies_to_its_helper_too():
    args = ["--ros-args", "-r", "reference:=/shared/reference"]
    with ros_context(92, args) as context:
        controller = ControllerNode(context=context)
        watcher = Node("watcher", context=context, use_global_arguments=False)
        with executor_for(context, controller, watcher) as executor:
            assert spin_until(executor, lambda: ("controller_node_intake", "/")
                              in watcher.get_node_names_and_namespaces())
            assert _graph(watcher, "controller_node_intake", "/") == {"/shared/reference"}


def test_sim_time_follows_the_clock_of_the_nodes_own_namespace():
    with ros_context(93) as context:
        follower = ControllerNode(context=context, namespace="/leg1",
                                  parameter_overrides=[Parameter("use_sim_time", value=True)])
        clocks = Node("clocks", context=context, use_global_arguments=False)
        own = clocks.create_publisher(Clock, "/leg1/clock", c.CLOCK_QOS)
        other = clocks.create_publisher(Clock, "/clock", c.CLOCK_QOS)
        with executor_for(context, follower, clocks) as executor:
            assert spin_until(executor, lambda: own.get_subscription_count() >= 1)
            other.publish(Clock(clock=_stamp(7.0)))
            own.publish(Clock(clock=_stamp(2.5)))
            assert spin_until(executor, lambda: follower.get_clock().now().nanoseconds == 2_500_000_000)
            time.sleep(0.1)
            executor.spin_once(timeout_sec=0.05)
            assert follower.get_clock().now().nanoseconds == 2_500_000_000  # /clock is another leg's


def _stamp(seconds: float):
    from builtin_interfaces.msg import Time

    return Time(sec=int(seconds), nanosec=int(round((seconds % 1) * 1e9)))


def test_the_sims_topics_are_relative_so_its_namespace_holds_them_all():
    with ros_context(94) as context:
        sim = SimNode(context=context, namespace="/lab/leg3")
        try:
            names = {p.topic_name for p in sim.publishers} | {s.topic_name for s in sim.subscriptions}
            ros = ("/rosout", "/parameter_events")
            assert all(n.startswith("/lab/leg3/") or n in ros for n in names), names
            assert "/lab/leg3/clock" in names
        finally:
            sim.destroy_node()


# --- two legs, one graph --------------------------------------------------------------------------
CONFIG = ROOT / "ros2_ws" / "config"
# Different plants and gains: a message crossing legs, or a parameter file that did not
# apply in the namespace, breaks the equality with the leg's own offline run.
LEGS = {"/leg1": (1.0, CONFIG / "paper_gains.yaml"), "/leg2": (1.3, CONFIG / "pso_nominal_gains.yaml")}
DURATION_S = 0.5


@pytest.fixture(scope="module")
def two_legs(tmp_path_factory):
    base = tmp_path_factory.mktemp("legs")
    procs = {ns: subprocess.Popen(["bash", str(LAUNCH), "--namespace", ns, "--scale", str(scale),
                                   "--params", str(params), "--duration", str(DURATION_S),
                                   "--domain-id", "90", "--bag", str(base / ns.strip("/"))],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
                                  cwd=ROOT)
             for ns, (scale, params) in LEGS.items()}
    outs = {}
    try:
        for ns, proc in procs.items():
            stdout, stderr = proc.communicate(timeout=300)
            outs[ns] = (proc.returncode, stdout, stderr, base / ns.strip("/"))
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
    return outs


@pytest.mark.parametrize("ns", LEGS)
def test_each_leg_of_two_in_one_graph_records_only_its_own_topics(two_legs, ns):
    code, stdout, stderr, bag = two_legs[ns]
    assert code == 0, stdout + stderr
    assert f"domain 90, namespace {ns}" in stdout and f"(namespace {ns})" in stdout
    assert "\r" not in stdout and "launch.sh: t " not in stdout  # no progress line off a terminal
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    topics = {t["topic_metadata"]["name"] for t in meta["topics_with_message_count"]}
    assert topics == {resolve(t, ns) for t in c.STACK_TOPICS}
    report = summary(bag)  # read under the root names
    assert report["namespace"] == ns and report["samples"] == 500 and report["missing_samples"] == 0
    assert report["counts"][resolve(c.JOINT_STATES)] == 500


@pytest.mark.parametrize("ns", LEGS)
def test_each_legs_bag_equals_its_own_offline_run(two_legs, ns):
    bag = two_legs[ns][3]
    scale, params = LEGS[ns]
    gains = load_parameters(params).gains
    assert gains != load_parameters(LEGS["/leg1"][1]).gains or ns == "/leg1"
    offline = simulate(gains, ClosedLoopSettings(duration_s=DURATION_S, scale=scale))
    trial = analyse(open_bag(bag), plot_points=None)  # under the root names
    assert trial.samples == 500
    np.testing.assert_array_equal(trial.series["x"], offline.x)
    np.testing.assert_array_equal(trial.series["u"], offline.u)
    np.testing.assert_allclose(trial.table.cost, offline.table.cost, rtol=1e-9, atol=0)


@pytest.mark.parametrize("namespace", ["leg1", "/leg 1", "/1leg", "/leg1/", "//leg1"])
def test_a_namespace_that_is_not_a_ros_namespace_exits_2_before_starting(tmp_path, namespace):
    out = subprocess.run(["bash", str(LAUNCH), "--namespace", namespace, "--bag", str(tmp_path / "never")],
                         capture_output=True, text=True, timeout=60, env=ENV, cwd=ROOT)
    assert out.returncode == 2 and "--namespace must be a ROS namespace" in out.stderr, out.stderr
    assert not (tmp_path / "never").exists()


def test_a_composed_stack_runs_in_a_namespace_too(tmp_path):
    out = subprocess.run(["bash", str(LAUNCH), "--topology", "single-process", "--namespace", "/leg3",
                          "--duration", "0.2", "--domain-id", "91", "--bag", str(tmp_path / "bag")],
                         capture_output=True, text=True, timeout=180, env=ENV, cwd=ROOT)
    assert out.returncode == 0, out.stdout + out.stderr
    report = summary(tmp_path / "bag")
    assert report["namespace"] == "/leg3" and report["samples"] == 200 and report["missing_samples"] == 0
