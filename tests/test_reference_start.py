"""The reference node starts (publishes its look-ahead) only once it can hear the plant: its
readers of /reference matched and, when it waits for readers at all, the plant's writer on
the topic it follows. A reader matched later would, in lockstep, miss the samples the plant
publishes while it waits for the reference past the look-ahead, and the stall would cut
samples out of the trial.

ROS domain id 171 is this file's.
"""

from __future__ import annotations

from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from trajectory_msgs.msg import JointTrajectory

from reference_node.node import ReferenceNode
from stack_common import contract as c
from tests.ros_helpers import executor_for, ros_context, spin_for, spin_until


def test_the_reference_waits_for_the_plant_it_follows():
    with ros_context(171) as context:
        reference = ReferenceNode(context=context, parameter_overrides=[
            Parameter("use_sim_time", value=True), Parameter("wait_for_subscribers", value=1),
            Parameter("settle_s", value=0.0)])
        reader = Node("reader", context=context)
        received = []
        reader.create_subscription(JointTrajectory, c.REFERENCE, received.append, c.REFERENCE_QOS)
        with executor_for(context, reference, reader) as executor:
            assert spin_until(executor, lambda: reference.pub.get_subscription_count() >= 1)
            # Its reader is there, the plant is not: it cannot hear the plant, so it waits.
            spin_for(executor, 0.3)
            assert not reference.started and not received
            plant = Node("plant", context=context)
            plant.create_publisher(Clock, c.CLOCK, c.CLOCK_QOS)
            executor.add_node(plant)
            assert spin_until(executor, lambda: reference.started and received)
            assert reference.next_k > 0
