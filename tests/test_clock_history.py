"""Sample 0's /clock reaches a recorder that matched after it went out.

/clock has more readers than the plant can count on (every node with sim time), so the
plant's start-up wait does not ensure the recorder's /clock reader is matched; the topic is
transient local, and the recorder's reader (its QoS from the contract) gets the history.

ROS domain id 98 is this file's.
"""

from __future__ import annotations

from rclpy.node import Node
from rosgraph_msgs.msg import Clock

from recorder.node import recording_qos
from stack_common import contract as c
from stack_common.conversions import clock_msg
from stack_common.plant_endpoints import create_plant_publishers
from tests.ros_helpers import executor_for, ros_context, spin_until


def test_a_recorder_that_matches_late_still_gets_sample_0s_clock():
    with ros_context(98) as context:
        plant = Node("plant", context=context)
        _, _, pub_clock, _ = create_plant_publishers(plant)
        pub_clock.publish(clock_msg(0, 1000.0))
        pub_clock.publish(clock_msg(10, 1000.0))
        late = Node("recorder", context=context)
        received = []
        late.create_subscription(Clock, c.CLOCK, received.append, recording_qos(c.CLOCK))
        with executor_for(context, plant, late) as executor:
            assert spin_until(executor, lambda: len(received) == 2)
        assert [m.clock.sec * 10**9 + m.clock.nanosec for m in received] == [0, 10_000_000]
