"""The publishers every plant offers (INTERFACES.md): sim_node and the hardware bridge
create them here, so the two cannot drift apart in topic, type or QoS."""

from __future__ import annotations

from typing import NamedTuple

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import WrenchStamped
from rclpy.node import Node
from rclpy.publisher import Publisher
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from . import contract as c


class PlantPublishers(NamedTuple):
    state: Publisher  # /joint_states
    grf: Publisher  # /grf
    clock: Publisher  # /clock
    diagnostics: Publisher  # /diagnostics


def create_plant_publishers(node: Node) -> PlantPublishers:
    return PlantPublishers(
        node.create_publisher(JointState, c.JOINT_STATES, c.STATE_QOS),
        node.create_publisher(WrenchStamped, c.GRF, c.STATE_QOS),
        node.create_publisher(Clock, c.CLOCK, c.CLOCK_QOS),
        node.create_publisher(DiagnosticArray, c.DIAGNOSTICS, c.DIAGNOSTICS_QOS))
