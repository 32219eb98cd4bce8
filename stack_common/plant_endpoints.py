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
from .conversions import clock_cdr, grf_cdr, joint_state_cdr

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


def sample_messages(state: Publisher, grf: Publisher, clock: Publisher | None, sample, rate_hz: float,
                    clock_every: int, n_samples: int | None) -> list:
    """(publisher, serialized message) pairs of sample k (a ``stack_common.plant_run.PlantSample``):
    /grf, /joint_states, and /clock on its decimation (``clock`` None: without it, for a
    loop that publishes the clock itself: :func:`clock_message`); the GRF first, so a
    controller has it when the state arrives."""
    k = sample.k
    out = [(grf, grf_cdr(k, rate_hz, sample.grf[0], sample.grf[1])),
           (state, joint_state_cdr(k, rate_hz, sample.state, sample.effort))]
    if clock is not None and (tick := clock_message(clock, k, rate_hz, clock_every, n_samples)) is not None:
        out.append(tick)
    return out


def clock_message(clock: Publisher, k: int, rate_hz: float, clock_every: int,
                  n_samples: int | None) -> tuple | None:
    """(publisher, serialized /clock) of sample k on the clock's decimation, else None."""
    return (clock, clock_cdr(k, rate_hz)) if publishes_clock(k, clock_every, n_samples) else None
