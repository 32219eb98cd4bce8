"""A rosbag2 (Jazzy, metadata version 9) bag directory with one MCAP file.

On-disk conventions followed (those of rosbag2_storage_mcap):

* ``<dir>/<dir name>_0.mcap``: header profile ``ros2``; one schema per type, named
  ``pkg/msg/Type``, encoding ``ros2msg``, data = the complete definition
  (:mod:`recorder.msgdefs`); one channel per topic, message encoding ``cdr``, channel
  metadata ``offered_qos_profiles`` (the YAML list rosbag2 writes) and
  ``topic_type_hash``; zstd-compressed chunks with message indexes and a summary;
  a metadata record ``rosbag2`` with ``serialized_metadata`` and ``ROS_DISTRO``.
* ``<dir>/metadata.yaml``: ``rosbag2_bagfile_information`` version 9, key order and
  block style as rosbag2 (yaml-cpp) emits it.

Messages are written as received (serialized CDR bytes); nothing is decoded.
No rclpy here.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from mcap.writer import CompressionType, Writer

from .msgdefs import full_definition, type_hash

METADATA_VERSION = 9
ROS_DISTRO = "jazzy"
INFINITE_SEC, INFINITE_NSEC = 9223372036, 854775807  # RMW_DURATION_INFINITE
CHUNK_SIZE = 768 * 1024  # rosbag2_storage_mcap's default chunk size


@dataclass
class QosRecord:
    """One offered QoS profile in rosbag2's vocabulary (history 'keep_last', …)."""

    history: str = "keep_last"
    depth: int = 0
    reliability: str = "reliable"
    durability: str = "volatile"
    deadline: tuple[int, int] = (INFINITE_SEC, INFINITE_NSEC)
    lifespan: tuple[int, int] = (INFINITE_SEC, INFINITE_NSEC)
    liveliness: str = "automatic"
    liveliness_lease_duration: tuple[int, int] = (INFINITE_SEC, INFINITE_NSEC)
    avoid_ros_namespace_conventions: bool = False


def _qos_lines(profiles: list[QosRecord], indent: str) -> list[str]:
    """The block sequence yaml-cpp emits for a list of QoS profiles."""
    if not profiles:
        return [indent + "[]"]
    lines = []
    for q in profiles:
        body = [f"history: {q.history}", f"depth: {q.depth}", f"reliability: {q.reliability}",
                f"durability: {q.durability}"]
        for name in ("deadline", "lifespan"):
            sec, nsec = getattr(q, name)
            body += [f"{name}:", f"  sec: {sec}", f"  nsec: {nsec}"]
        sec, nsec = q.liveliness_lease_duration
        body += [f"liveliness: {q.liveliness}", "liveliness_lease_duration:", f"  sec: {sec}",
                 f"  nsec: {nsec}",
                 f"avoid_ros_namespace_conventions: {str(q.avoid_ros_namespace_conventions).lower()}"]
        lines.append(indent + "- " + body[0])
        lines += [indent + "  " + line for line in body[1:]]
    return lines


def qos_yaml(profiles: list[QosRecord]) -> str:
    """The channel metadata string ``offered_qos_profiles``."""
    return "\n".join(_qos_lines(profiles, ""))


@dataclass
class Topic:
    name: str
    type: str
    qos: list[QosRecord]
    channel_id: int
    count: int = 0
    type_hash: str = ""


@dataclass
class BagWriter:
    """Write one bag directory; ``close()`` finalises the MCAP file and metadata.yaml."""

    directory: Path
    compression: str = "zstd"
    topics: dict[str, Topic] = field(default_factory=dict)
    custom_data: dict[str, str] = field(default_factory=dict)  # rosbag2's map<string, string>

    def __post_init__(self) -> None:
        self.directory = Path(self.directory)
        if self.directory.exists() and any(self.directory.iterdir()):
            raise FileExistsError(f"bag directory {self.directory} exists and is not empty")
        self.directory.mkdir(parents=True, exist_ok=True)
        self.file_name = f"{self.directory.resolve().name}_0.mcap"
        self._stream = open(self.directory / self.file_name, "wb")  # noqa: SIM115 (closed in close())
        compression = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                       "none": CompressionType.NONE}[self.compression]
        self._writer = Writer(self._stream, chunk_size=CHUNK_SIZE, compression=compression)
        self._writer.start(profile="ros2", library="prosthesis_stack recorder (rosbag2 conventions)")
        self._schemas: dict[str, int] = {}
        self.start_ns: int | None = None
        self.end_ns: int | None = None
        self.closed = False

    def add_topic(self, name: str, msg_type: str, qos: list[QosRecord]) -> Topic:
        if name in self.topics:
            return self.topics[name]
        schema_id = self._schemas.get(msg_type)
        if schema_id is None:
            schema_id = self._writer.register_schema(
                name=msg_type, encoding="ros2msg", data=full_definition(msg_type).encode())
            self._schemas[msg_type] = schema_id
        digest = type_hash(msg_type)
        channel_id = self._writer.register_channel(
            topic=name, message_encoding="cdr", schema_id=schema_id,
            metadata={"offered_qos_profiles": qos_yaml(qos), "topic_type_hash": digest})
        topic = Topic(name, msg_type, qos, channel_id, type_hash=digest)
        self.topics[name] = topic
        return topic

    def write(self, topic: Topic, data: bytes, log_time_ns: int, publish_time_ns: int) -> None:
        self._writer.add_message(channel_id=topic.channel_id, log_time=log_time_ns, data=data,
                                 publish_time=publish_time_ns, sequence=topic.count)
        topic.count += 1
        if self.start_ns is None or log_time_ns < self.start_ns:
            self.start_ns = log_time_ns
        if self.end_ns is None or log_time_ns > self.end_ns:
            self.end_ns = log_time_ns

    @property
    def message_count(self) -> int:
        return sum(t.count for t in self.topics.values())

    def metadata_yaml(self, top_level: bool = True) -> str:
        start = self.start_ns or 0
        duration = (self.end_ns - self.start_ns) if self.start_ns is not None else 0
        i = "  " if top_level else ""
        lines = [f"{i}version: {METADATA_VERSION}", f"{i}storage_identifier: mcap",
                 f"{i}duration:", f"{i}  nanoseconds: {duration}",
                 f"{i}starting_time:", f"{i}  nanoseconds_since_epoch: {start}",
                 f"{i}message_count: {self.message_count}"]
        if self.topics:
            lines.append(f"{i}topics_with_message_count:")
            for t in self.topics.values():
                lines += [f"{i}  - topic_metadata:", f"{i}      name: {t.name}", f"{i}      type: {t.type}",
                          f"{i}      serialization_format: cdr", f"{i}      offered_qos_profiles:"]
                lines += _qos_lines(t.qos, f"{i}        ")
                lines += [f"{i}      type_description_hash: {t.type_hash}",
                          f"{i}    message_count: {t.count}"]
        else:
            lines.append(f"{i}topics_with_message_count: []")
        lines += [f'{i}compression_format: ""', f'{i}compression_mode: ""',
                  f"{i}relative_file_paths:", f"{i}  - {self.file_name}",
                  f"{i}files:", f"{i}  - path: {self.file_name}", f"{i}    starting_time:",
                  f"{i}      nanoseconds_since_epoch: {start}", f"{i}    duration:",
                  f"{i}      nanoseconds: {duration}", f"{i}    message_count: {self.message_count}",
                  *self._custom_data_lines(i), f"{i}ros_distro: {ROS_DISTRO}"]
        text = "\n".join(lines)
        return ("rosbag2_bagfile_information:\n" + text) if top_level else text

    def _custom_data_lines(self, indent: str) -> list[str]:
        if not self.custom_data:
            return [f"{indent}custom_data: ~"]
        return [f"{indent}custom_data:"] + [f"{indent}  {json.dumps(str(k))}: {json.dumps(str(v))}"
                                            for k, v in self.custom_data.items()]

    def close(self) -> None:
        """Finish the MCAP file (summary, indexes) and write metadata.yaml, atomically."""
        if self.closed:
            return
        self.closed = True
        self._writer.add_metadata("rosbag2", {"serialized_metadata": self.metadata_yaml(top_level=False),
                                              "ROS_DISTRO": ROS_DISTRO})
        self._writer.finish()
        self._stream.flush()
        os.fsync(self._stream.fileno())
        self._stream.close()
        tmp = self.directory / "metadata.yaml.tmp"
        tmp.write_text(self.metadata_yaml() + "\n")
        tmp.replace(self.directory / "metadata.yaml")
