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


def clock_every_from(value) -> int:
    """The validated ``clock_every`` parameter (an integer >= 1)."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"clock_every must be an integer >= 1 (publish /clock every n-th sample), "
                         f"got {value!r}")
    return value


def publishes_clock(k: int, clock_every: int, last_k: int | None = None) -> bool:
    """Whether sample k's time goes out on /clock: every n-th sample, and the run's last."""
    return k % clock_every == 0 or k == last_k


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
