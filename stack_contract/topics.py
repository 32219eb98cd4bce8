"""What the stack publishes: each topic's message type and the QoS its publishers offer.

The QoS is plain data here (:class:`Qos`); ``stack_common.contract`` builds the rclpy
profiles from it, the recorder stores it in the bag, and the offline analysis checks a
bag's topic types against :data:`TOPICS` without ROS.
"""

from __future__ import annotations

from dataclasses import dataclass

from .names import CLOCK, COMMANDS, CONTROLLER_STATE, DIAGNOSTICS, GRF, JOINT_STATES, REFERENCE

# Message types as rosbag2 and MCAP schemas name them.
JOINT_STATE = "sensor_msgs/msg/JointState"
WRENCH_STAMPED = "geometry_msgs/msg/WrenchStamped"
FLOAT64_MULTI_ARRAY = "std_msgs/msg/Float64MultiArray"
JOINT_TRAJECTORY = "trajectory_msgs/msg/JointTrajectory"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"
CLOCK_TYPE = "rosgraph_msgs/msg/Clock"


@dataclass(frozen=True)
class Qos:
    """A publisher's QoS: always KEEP_LAST and RELIABLE on this stack."""

    depth: int  # samples kept for late or slow readers
    transient_local: bool = False  # a late-joining reader gets the kept history


# Writers keep 1000 samples (1 s at 1 kHz): a reliable KEEP_LAST writer drops samples a
# slow reader (the recorder, starved by a SCHED_FIFO plant and controller) has not yet
# acknowledged once its history is full, so the history is what bounds a bag's completeness.
STATE_QOS = Qos(1000)  # /joint_states and /grf
# The controller reads states and GRFs with a history of one: in lockstep at most one is
# in flight; in realtime a controller that fell behind answers the newest sample instead
# of working through a backlog of stale ones.
CONTROLLER_INPUT_QOS = Qos(1)
COMMAND_QOS = Qos(1000)
REFERENCE_QOS = Qos(1000, transient_local=True)
CONTROLLER_STATE_QOS = Qos(1000)
DIAGNOSTICS_QOS = Qos(10)
# Transient local: a reader that matches after sample 0 went out (the recorder, when
# discovery finds its /clock reader later than its /joint_states one) still gets it; the
# plant waits for its readers of /joint_states and /grf, and /clock has more readers (every
# node with sim time) than it can count on. Once seen here: a lockstep bag with 100 of its 101.
CLOCK_QOS = Qos(1000, transient_local=True)


@dataclass(frozen=True)
class Topic:
    name: str
    msgtype: str  # "pkg/msg/Name"
    qos: Qos  # what its publishers offer


TOPICS = (
    Topic(JOINT_STATES, JOINT_STATE, STATE_QOS),
    Topic(GRF, WRENCH_STAMPED, STATE_QOS),
    Topic(COMMANDS, FLOAT64_MULTI_ARRAY, COMMAND_QOS),
    Topic(REFERENCE, JOINT_TRAJECTORY, REFERENCE_QOS),
    Topic(CONTROLLER_STATE, FLOAT64_MULTI_ARRAY, CONTROLLER_STATE_QOS),
    Topic(DIAGNOSTICS, DIAGNOSTIC_ARRAY, DIAGNOSTICS_QOS),
    Topic(CLOCK, CLOCK_TYPE, CLOCK_QOS),
)
TOPIC_TYPES = {t.name: t.msgtype for t in TOPICS}
