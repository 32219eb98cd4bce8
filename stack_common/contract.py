"""The interface contract of ros2_ws/INTERFACES.md for the nodes: names, topics, rclpy QoS.

Every node of the stack (sim, controller, reference, recorder) and any hardware
bridge import these. The contract itself is the rclpy-free :mod:`stack_contract`
(names, layouts, the QoS as plain data); this module re-exports its names and builds
the rclpy QoS profiles from it.

The topic names here are the ones the nodes declare: **relative**, so ROS resolves them
against each node's namespace (the root by default: ``joint_states`` is ``/joint_states``;
with ``-r __ns:=/leg1`` it is ``/leg1/joint_states``). ``stack_contract.names`` has the same
topics under their root names, as a bag at the root holds them; :func:`resolve` maps one
to the other.
"""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from stack_contract import names, topics
from stack_contract.names import (  # noqa: F401 (re-exported: the contract is these names plus the QoS)
    BRIDGE_NODE,
    COMMAND_LABEL,
    CONTROLLER_NODE,
    CONTROLLER_STATE_FIELDS,
    CONTROLLER_STATE_LABEL,
    CONTROLLER_STATE_SIZE,
    CONTROLLER_STATE_SLICES,
    DEFAULT_RATE_HZ,
    GRF_FRAME,
    HOLD_NODE,
    JOINT_INDEX,
    JOINT_NAMES,
    N_JOINTS,
    PLANT_NODES,
    RECORDER_NODE,
    REFERENCE_NODE,
    SIM_NODE,
    resolve,
)

# Topics, relative to the node's namespace (stack_contract.names has them at the root).
JOINT_STATES = names.relative(names.JOINT_STATES)
GRF = names.relative(names.GRF)
COMMANDS = names.relative(names.COMMANDS)
REFERENCE = names.relative(names.REFERENCE)
CONTROLLER_STATE = names.relative(names.CONTROLLER_STATE)
DIAGNOSTICS = names.relative(names.DIAGNOSTICS)
CLOCK = names.relative(names.CLOCK)
STACK_TOPICS = tuple(names.relative(t) for t in names.STACK_TOPICS)

# Node-local command-line arguments of every stack node: its sim time (rclpy's time source
# subscribes to /clock) follows the clock of its own namespace, the one its plant publishes.
# At the root this is /clock itself.
OWN_CLOCK_ARGS = ("--ros-args", "-r", f"{names.CLOCK}:={CLOCK}")


def with_own_clock(kwargs: dict) -> dict:
    """rclpy ``Node`` keyword arguments plus :data:`OWN_CLOCK_ARGS`."""
    return {**kwargs, "cli_args": [*(kwargs.get("cli_args") or ()), *OWN_CLOCK_ARGS]}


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

# (topic, message type as "pkg/msg/Name", publisher QoS): what the stack publishes
# (relative names: in the node's namespace).
TOPICS = tuple((names.relative(t.name), t.msgtype, qos_profile(t.qos)) for t in topics.TOPICS)
