"""Contract-conformant bags written from the core's offline closed loop, for tests and benchmarks.

The bag is written with the ``rosbags`` package's rosbag2 writer (storage mcap, zstd
chunks, ros2msg schemas, cdr), an implementation independent of ours, with the
topics, types and stamps of ``ros2_ws/INTERFACES.md``. The real stack's recorder
writes the same thing; these bags let the analysis be tested without the ROS graph.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from prosthesis_core.closed_loop import ClosedLoopResult
from prosthesis_core.controller import ControllerConfig
from prosthesis_core.model import grf_joint_torque
from stack_contract import cdr
from stack_contract.names import COMMAND_LABEL, GRF_FRAME, JOINT_NAMES, stamp_ns
from stack_contract.names import CONTROLLER_STATE_LABEL as STATE_LABEL
from stack_contract.topics import TOPIC_TYPES as CONTRACT

JOINTS = JOINT_NAMES


def trial_messages(result: ClosedLoopResult, *, repeat: int = 1, reference_lead: int = 1):
    """(topic, log_time_ns, payload) for every sample of the trial, in recording order.

    ``repeat`` > 1 plays the same trial again with later stamps (a long bag, cheaply).
    """
    rate = result.settings.rate_hz
    geometry = ControllerConfig().geometry()
    te = np.empty(3)
    n = len(result.t)
    # The reference node's report of where the reference came from (a stack bag has it).
    gait_status = [] if result.gait is None else [
        (0, "reference_node", "ok", "", [("gait", json.dumps(result.gait.to_dict()))])]
    for rep in range(repeat):
        for i in range(n):
            k = rep * n + i
            t_ns = stamp_ns(k, rate)
            q, dq = result.x[i, :3], result.x[i, 3:]
            fx, fz = result.grf[i]
            grf_joint_torque(np.ascontiguousarray(q), fx, fz, geometry[0], geometry[1], te)
            r = result.reference[i]
            yield "/reference", max(t_ns - reference_lead * 1_000_000, 0), cdr.joint_trajectory_writer(
                t_ns, JOINTS, [(r[:3], r[3:6], r[6:9], (), 0)]).bytes()
            yield "/clock", t_ns, cdr.write_clock(t_ns)
            yield "/joint_states", t_ns, cdr.joint_state_writer(
                t_ns, JOINTS, q, dq, result.u[i - 1] if i else np.zeros(3)).bytes()
            yield "/grf", t_ns, cdr.wrench_stamped_writer(t_ns, GRF_FRAME, (-fx, 0.0, fz),
                                                          (0.0, 0.0, 0.0)).bytes()
            yield "/effort_controller/commands", t_ns + 1000, cdr.float64_multi_array_writer(
                COMMAND_LABEL, result.u[i]).bytes()
            state = np.concatenate([[k / rate], result.qr[i], result.dqr[i], result.s[i],
                                    result.s_delta[i], result.p_hat[i], result.u[i], te])
            yield "/controller/state", t_ns + 2000, cdr.float64_multi_array_writer(STATE_LABEL, state).bytes()
            if i % 100 == 0:
                yield "/diagnostics", t_ns + 3000, cdr.diagnostic_array_writer(
                    t_ns, [(0, "controller_node", "ok", "", [("rate_hz", f"{rate:g}")])]
                    + (gait_status if k == 0 else [])).bytes()


def write_trial_bag(path, result: ClosedLoopResult, *, repeat: int = 1, custom_data: dict | None = None,
                    topics=None, compress: bool = True) -> Path:
    """A rosbag2 bag directory at ``path`` holding ``result`` on the contract's topics.

    ``custom_data`` defaults to the trial's settings (the keys of ``tuner evaluate --json``).
    """
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.enums import CompressionFormat, CompressionMode
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    typestore = get_typestore(Stores.ROS2_JAZZY)
    topics = tuple(topics) if topics is not None else tuple(CONTRACT)
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    if compress:
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    if custom_data is None:
        custom_data = {k: json.dumps(v) for k, v in result.settings.to_dict().items()}
    with writer:
        for key, value in custom_data.items():
            writer.set_custom_data(key, value)
        connections = {t: writer.add_connection(t, CONTRACT[t], typestore=typestore) for t in topics}
        for topic, log_time, payload in trial_messages(result, repeat=repeat):
            if topic in connections:
                writer.write(connections[topic], log_time, payload)
    return path


def write_trial_mcap(path, result: ClosedLoopResult, *, repeat: int = 1, chunk_size: int = 64 * 1024) -> Path:
    """A bare ``.mcap`` (profile ros2, zstd chunks of ``chunk_size``) holding ``result``.

    Written with the ``mcap`` package's writer, for chunk sizes the rosbags writer does
    not offer; the schema texts are left empty (the analysis goes by schema name).
    """
    from mcap.writer import CompressionType, Writer

    path = Path(path)
    with path.open("wb") as handle:
        writer = Writer(handle, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        writer.start(profile="ros2")
        channels = {}
        for topic, msgtype in CONTRACT.items():
            schema = writer.register_schema(msgtype, "ros2msg", b"")
            channels[topic] = writer.register_channel(topic, "cdr", schema)
        for topic, log_time, payload in trial_messages(result, repeat=repeat):
            writer.add_message(channels[topic], log_time, payload, log_time)
        writer.finish()
    return path
