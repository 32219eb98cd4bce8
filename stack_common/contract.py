"""The interface contract of ros2_ws/INTERFACES.md as constants: names, topics, QoS, layouts.

Every node of the stack (sim, controller, reference, recorder) and any hardware
bridge import these, so the contract is written down once in code. The names and
layouts live in the rclpy-free ``stack_common.names``; this module adds the QoS.
"""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from stack_contract.names import (  # noqa: F401 (re-exported: the contract is these names plus the QoS)
    BRIDGE_NODE,
    CLOCK,
    COMMAND_LABEL,
    COMMANDS,
    CONTROLLER_NODE,
    CONTROLLER_STATE,
    CONTROLLER_STATE_FIELDS,
    CONTROLLER_STATE_LABEL,
    CONTROLLER_STATE_SIZE,
    CONTROLLER_STATE_SLICES,
    DEFAULT_RATE_HZ,
    DIAGNOSTICS,
    GRF,
    GRF_FRAME,
    JOINT_INDEX,
    JOINT_NAMES,
    JOINT_STATES,
    N_JOINTS,
    PLANT_NODES,
    RECORDER_NODE,
    REFERENCE,
    REFERENCE_NODE,
    SIM_NODE,
)


def _reliable(depth: int, durability=DurabilityPolicy.VOLATILE) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE, durability=durability)


# Writers keep 1000 samples (1 s at 1 kHz): a reliable KEEP_LAST writer drops samples a
# slow reader (the recorder, starved by a SCHED_FIFO plant and controller) has not yet
# acknowledged once its history is full, so the history is what bounds a bag's completeness.
STATE_QOS = _reliable(1000)  # /joint_states and /grf
# The controller reads states and GRFs with a history of one: in lockstep at most one is
# in flight; in realtime a controller that fell behind answers the newest sample instead
# of working through a backlog of stale ones.
CONTROLLER_INPUT_QOS = _reliable(1)
COMMAND_QOS = _reliable(1000)
REFERENCE_QOS = _reliable(1000, DurabilityPolicy.TRANSIENT_LOCAL)
CONTROLLER_STATE_QOS = _reliable(1000)
DIAGNOSTICS_QOS = _reliable(10)
CLOCK_QOS = _reliable(1000)

# (topic, message type as "pkg/msg/Name", publisher QoS): what the stack publishes.
TOPICS = (
    (JOINT_STATES, "sensor_msgs/msg/JointState", STATE_QOS),
    (GRF, "geometry_msgs/msg/WrenchStamped", STATE_QOS),
    (COMMANDS, "std_msgs/msg/Float64MultiArray", COMMAND_QOS),
    (REFERENCE, "trajectory_msgs/msg/JointTrajectory", REFERENCE_QOS),
    (CONTROLLER_STATE, "std_msgs/msg/Float64MultiArray", CONTROLLER_STATE_QOS),
    (DIAGNOSTICS, "diagnostic_msgs/msg/DiagnosticArray", DIAGNOSTICS_QOS),
    (CLOCK, "rosgraph_msgs/msg/Clock", CLOCK_QOS),
)
