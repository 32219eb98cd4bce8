"""Names of the interface contract (ros2_ws/INTERFACES.md): joints, topics, nodes, the
/controller/state layout, and stamp <-> sample index.

The topics are named here as they are at the root namespace, where the stack runs by
default and where a bag's reader finds them (``/joint_states`` ...). The nodes declare
them relative (:func:`relative`, ``stack_common.contract``), so ROS resolves them against
each node's namespace and a whole leg moves with ``--ros-args -r __ns:=/leg1``
(``/leg1/joint_states`` ...); a bag's reader finds the namespace it was recorded in with
:func:`bag_namespace` and reads its topics under the root names (:func:`root_name`).
"""

from __future__ import annotations

import numpy as np

from prosthesis_core.controller import MONITOR_SLICES
from prosthesis_core.model import N_PARAMS

JOINT_NAMES = ("hip_vertical", "thigh", "knee")
JOINT_INDEX = {name: i for i, name in enumerate(JOINT_NAMES)}
N_JOINTS = len(JOINT_NAMES)
DEFAULT_RATE_HZ = 1000.0

GRF_FRAME = "treadmill"  # x forward, y left, z up (REP 103)

# Topics, as named at the root namespace (the nodes declare them relative: relative()).
JOINT_STATES = "/joint_states"
GRF = "/grf"
COMMANDS = "/effort_controller/commands"
REFERENCE = "/reference"
CONTROLLER_STATE = "/controller/state"
DIAGNOSTICS = "/diagnostics"
CLOCK = "/clock"
STACK_TOPICS = (JOINT_STATES, GRF, COMMANDS, REFERENCE, CONTROLLER_STATE, DIAGNOSTICS, CLOCK)

# Node names (the parameter files key on them).
SIM_NODE = "sim_node"
CONTROLLER_NODE = "controller_node"
REFERENCE_NODE = "reference_node"
RECORDER_NODE = "recorder"
BRIDGE_NODE = "hardware_bridge"  # the plant when the leg is a rig
HOLD_NODE = "hold_posture"  # hardware_bridge.hold, for bringing a rig up
PLANT_NODES = (SIM_NODE, BRIDGE_NODE)

COMMAND_LABEL = ",".join(JOINT_NAMES)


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


def relative(topic: str) -> str:
    """A root name as a node declares it, relative to its namespace ('/joint_states' -> 'joint_states')."""
    return topic.lstrip("/")


def resolve(name: str, namespace: str = "/") -> str:
    """A topic name as ROS resolves it in ``namespace`` (before any remapping): a relative
    one below the namespace, an absolute one as it is."""
    if name.startswith("/"):
        return name
    return f"{namespace.rstrip('/')}/{name}"


def namespace_of(topic: str) -> str | None:
    """The namespace a resolved stack topic is in ('/leg1/joint_states' -> '/leg1', '/grf' -> '/');
    None for a topic that is not one of the stack's."""
    for root in STACK_TOPICS:
        if topic == root:
            return "/"
        if topic.endswith(root) and topic.startswith("/") and len(topic) > len(root):
            return topic[:-len(root)]
    return None


def bag_namespace(topics) -> str:
    """The namespace whose stack topics a bag holds ('/' when it holds none); ValueError when
    it holds those of more than one (two legs in one bag)."""
    found = sorted({ns for ns in map(namespace_of, topics) if ns is not None})
    if len(found) > 1:
        raise ValueError(f"the bag holds the stack topics of several namespaces: {', '.join(found)}")
    return found[0] if found else "/"


def root_name(topic: str, namespace: str) -> str:
    """A stack topic recorded in ``namespace`` under its root name ('/leg1/grf' -> '/grf');
    any other topic unchanged."""
    if namespace != "/" and namespace_of(topic) == namespace:
        return topic[len(namespace):]
    return topic


def stamp_ns(k: int, rate_hz: float) -> int:
    """Stamp of sample k in nanoseconds."""
    return int(round(k * 1e9 / rate_hz))


def sample_from_ns(ns: int, rate_hz: float) -> int:
    """The sample index k a stamp in nanoseconds stands for (nearest sample)."""
    return int(round(ns * rate_hz / 1e9))


def sample_from_seconds(t_s: float, rate_hz: float) -> int:
    """The sample index k of a time in seconds (a /controller/state t_s; nearest sample)."""
    return int(round(t_s * rate_hz))


# The same two for arrays (the same floating-point operations, rounding half to even as
# Python's round does).
def samples_from_ns(ns, rate_hz: float) -> np.ndarray:
    return np.rint(np.asarray(ns, dtype=np.int64).astype(np.float64) * rate_hz / 1e9).astype(np.int64)


def samples_from_seconds(t_s, rate_hz: float) -> np.ndarray:
    return np.rint(np.asarray(t_s, dtype=np.float64) * rate_hz).astype(np.int64)
