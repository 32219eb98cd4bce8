"""The publishers every plant offers (INTERFACES.md): sim_node and the hardware bridge
create them here, so the two cannot drift apart in topic, type or QoS.

``clock_every`` (a plant parameter, default 1): /clock carries every n-th sample's time
only. Sim time then advances in steps of n periods for the nodes that follow it, as with
rosbag2's player (40 Hz by default); every other topic keeps its own stamp t_k. Each
/clock message is one more delivery to every sim-time node and the recorder, so
launch.sh publishes it at 100 Hz (docs/ros_stack.md has the measurement)."""

from __future__ import annotations

from typing import NamedTuple

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import WrenchStamped
from rclpy.node import Node
from rclpy.publisher import Publisher
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from . import contract as c

CLOCK_EVERY_DEFAULT = 1


def publishes_clock(k: int, clock_every: int, n_samples: int | None = None) -> bool:
    """Whether sample k's time goes out on /clock: every n-th sample, and the run's last
    (k = n_samples − 1; ``None``: a run until stopped)."""
    return k % clock_every == 0 or (n_samples is not None and k == n_samples - 1)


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
