"""The interface contract of ros2_ws/INTERFACES.md for the nodes: names, topics, rclpy QoS.

Every node of the stack (sim, controller, reference, recorder) and any hardware
bridge import these. The contract itself is the rclpy-free :mod:`stack_contract`
(names, layouts, the QoS as plain data); this module re-exports its names and builds
the rclpy QoS profiles from it.
"""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from stack_contract import topics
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


def qos_profile(qos: topics.Qos) -> QoSProfile:
    """The rclpy profile of a contract QoS (KEEP_LAST, RELIABLE)."""
    durability = DurabilityPolicy.TRANSIENT_LOCAL if qos.transient_local else DurabilityPolicy.VOLATILE
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=qos.depth,
                      reliability=ReliabilityPolicy.RELIABLE, durability=durability)


STATE_QOS = qos_profile(topics.STATE_QOS)  # /joint_states and /grf
CONTROLLER_INPUT_QOS = qos_profile(topics.CONTROLLER_INPUT_QOS)
COMMAND_QOS = qos_profile(topics.COMMAND_QOS)
REFERENCE_QOS = qos_profile(topics.REFERENCE_QOS)
CONTROLLER_STATE_QOS = qos_profile(topics.CONTROLLER_STATE_QOS)
DIAGNOSTICS_QOS = qos_profile(topics.DIAGNOSTICS_QOS)
CLOCK_QOS = qos_profile(topics.CLOCK_QOS)

# (topic, message type as "pkg/msg/Name", publisher QoS): what the stack publishes.
TOPICS = tuple((t.name, t.msgtype, qos_profile(t.qos)) for t in topics.TOPICS)
