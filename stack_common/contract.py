"""The interface contract of ros2_ws/INTERFACES.md as constants: names, topics, QoS, layouts.

Every node of the stack (sim, controller, reference, recorder) and any hardware
bridge import these, so the contract is written down once in code.
"""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from prosthesis_core.controller import MONITOR_SLICES
from prosthesis_core.model import N_PARAMS

JOINT_NAMES = ("hip_vertical", "thigh", "knee")
JOINT_INDEX = {name: i for i, name in enumerate(JOINT_NAMES)}
N_JOINTS = len(JOINT_NAMES)
DEFAULT_RATE_HZ = 1000.0

GRF_FRAME = "treadmill"  # x forward, y left, z up (REP 103)

# Topics (absolute names: the stack runs in the root namespace).
JOINT_STATES = "/joint_states"
GRF = "/grf"
COMMANDS = "/effort_controller/commands"
REFERENCE = "/reference"
CONTROLLER_STATE = "/controller/state"
DIAGNOSTICS = "/diagnostics"
CLOCK = "/clock"

# Node names (the parameter files key on them).
SIM_NODE = "sim_node"
CONTROLLER_NODE = "controller_node"
REFERENCE_NODE = "reference_node"
RECORDER_NODE = "recorder"
BRIDGE_NODE = "hardware_bridge"  # the plant when the leg is a rig
PLANT_NODES = (SIM_NODE, BRIDGE_NODE)

COMMAND_LABEL = ",".join(JOINT_NAMES)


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


def _controller_state_labels() -> tuple[str, ...]:
    labels = ["t_s"]
    for field in ("qr", "dqr", "s", "s_delta"):
        labels += [f"{field}_{joint}" for joint in JOINT_NAMES]
    labels += [f"p_hat_{i}" for i in range(1, N_PARAMS + 1)]
    labels += [f"u_{joint}" for joint in JOINT_NAMES]
    labels += [f"te_hat_{joint}" for joint in JOINT_NAMES]
    return tuple(labels)


# /controller/state layout: t_s, then the core's monitor vector (qr, dqr, s, s_delta,
# p_hat in MONITOR_SLICES order), then the published effort u and the estimate T̂e.
CONTROLLER_STATE_FIELDS = _controller_state_labels()
CONTROLLER_STATE_LABEL = ",".join(CONTROLLER_STATE_FIELDS)
CONTROLLER_STATE_SIZE = len(CONTROLLER_STATE_FIELDS)
CONTROLLER_STATE_SLICES = {
    "t_s": slice(0, 1),
    **{name: slice(1 + s.start, 1 + s.stop) for name, s in MONITOR_SLICES.items()},
    "u": slice(21, 24),
    "te_hat": slice(24, 27),
}
assert CONTROLLER_STATE_SIZE == 27 and MONITOR_SLICES["p_hat"].stop == 20
