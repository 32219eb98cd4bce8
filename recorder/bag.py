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

What survives the recorder's death (kill -9, a crash, a power cut): a chunk is closed
and written once its oldest message has waited ``flush_period_s`` (0.2 s by default;
also at 768 KiB, rosbag2's chunk size) and fsync'ed right after in a thread of its own,
and ``metadata.yaml`` is written when the bag opens and rewritten after every flush, so
the messages on disk and the metadata agree. At most the last ``flush_period_s`` of
messages is lost; what is on disk lacks only the MCAP summary, which ``python -m
recorder repair BAG`` (:mod:`recorder.repair`) writes. While it records, the writer
holds an exclusive ``flock`` on the MCAP file.

Messages are written as received (serialized CDR bytes); nothing is decoded.
No rclpy here.
"""

from __future__ import annotations

import fcntl
import json
import os
import tempfile
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from mcap.writer import CompressionType, Writer

from .msgdefs import full_definition, type_hash

METADATA_VERSION = 9
ROS_DISTRO = "jazzy"
INFINITE_SEC, INFINITE_NSEC = 9223372036, 854775807  # RMW_DURATION_INFINITE
NO_MESSAGES_START_NS = 9223372036854775807  # rosbag2's starting_time of a bag with no message
CHUNK_SIZE = 768 * 1024  # rosbag2_storage_mcap's default chunk size
# A received message reaches the disk within this (plus one drain period of the node):
# the bound on what a dying recorder loses. 5 flushes a second cost 3-4 ms of CPU per
# second of a 1 kHz trial, 2-3 % of the recorder's (docs/ros_stack.md).
FLUSH_PERIOD_S = 0.2
LIBRARY = "prosthesis_stack recorder (rosbag2 conventions)"


class BagDirectoryError(Exception):
    """The bag directory cannot be used; the message names it and says why."""


def bag_directory_problem(path) -> str | None:
    """Why ``path`` cannot become a new bag directory, or None if it can.

    It must not exist, or be an empty directory; its nearest existing ancestor must be
    a directory this process can create entries in (tried with a temporary file, so a
    read-only file system, a permission or a root-squashed mount is found, not guessed).
    """
    path = Path(path)
    if path.exists():
        if not path.is_dir():
            return f"{path} exists and is not a directory"
        if any(path.iterdir()):
            return f"{path} exists and is not empty (a bag is written into a new directory)"
        probe_in = path
    elif os.path.lexists(path):
        return f"{path} is a broken symbolic link"
    else:
        probe_in = path.parent
        while not probe_in.exists():
            if os.path.lexists(probe_in):
                return f"cannot create {path}: {probe_in} is a broken symbolic link"
            probe_in = probe_in.parent
        if not probe_in.is_dir():
            return f"cannot create {path}: {probe_in} is not a directory"
    try:
        fd, probe = tempfile.mkstemp(dir=probe_in, prefix=".bag-write-test-")
    except OSError as exc:
        return f"cannot create {path}: {probe_in} is not writable ({exc.strerror})"
    os.close(fd)
    os.unlink(probe)
    return None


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


def qos_yaml(profiles: list[QosRecord]) -> str:
    """The channel metadata string ``offered_qos_profiles``: the block sequence
    yaml-cpp emits for a list of QoS profiles (``[]`` when empty)."""
    if not profiles:
        return "[]"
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
        lines.append("- " + body[0])
        lines += ["  " + line for line in body[1:]]
    return "\n".join(lines)


@dataclass
class Topic:
    name: str
    type: str
    qos_yaml: str  # offered_qos_profiles, as in the channel metadata
    channel_id: int
    count: int = 0
    type_hash: str = ""


@dataclass(frozen=True)
class BagContents:
    """What metadata.yaml describes: one MCAP file, its topics and message times."""

    file_name: str
    topics: tuple[Topic, ...]
    start_ns: int | None  # log time of the first message; None when there is none
    end_ns: int | None
    custom_data: Mapping[str, str]

    @property
    def message_count(self) -> int:
        return sum(t.count for t in self.topics)


def metadata_yaml(bag: BagContents, top_level: bool = True) -> str:
    """metadata.yaml's text (``top_level``) or the MCAP ``serialized_metadata`` (not nested)."""
    start = bag.start_ns if bag.start_ns is not None else NO_MESSAGES_START_NS
    duration = (bag.end_ns - bag.start_ns) if bag.start_ns is not None and bag.end_ns is not None else 0
    i = "  " if top_level else ""
    lines = [f"{i}version: {METADATA_VERSION}", f"{i}storage_identifier: mcap",
             f"{i}duration:", f"{i}  nanoseconds: {duration}",
             f"{i}starting_time:", f"{i}  nanoseconds_since_epoch: {start}",
             f"{i}message_count: {bag.message_count}"]
    if bag.topics:
        lines.append(f"{i}topics_with_message_count:")
        for t in bag.topics:
            lines += [f"{i}  - topic_metadata:", f"{i}      name: {t.name}", f"{i}      type: {t.type}",
                      f"{i}      serialization_format: cdr", f"{i}      offered_qos_profiles:"]
            lines += [f"{i}        {line}" for line in (t.qos_yaml or "[]").splitlines()]
            lines += [f"{i}      type_description_hash: {t.type_hash}",
                      f"{i}    message_count: {t.count}"]
    else:
        lines.append(f"{i}topics_with_message_count: []")
    lines += [f'{i}compression_format: ""', f'{i}compression_mode: ""',
              f"{i}relative_file_paths:", f"{i}  - {bag.file_name}",
              f"{i}files:", f"{i}  - path: {bag.file_name}", f"{i}    starting_time:",
              f"{i}      nanoseconds_since_epoch: {start}", f"{i}    duration:",
              f"{i}      nanoseconds: {duration}", f"{i}    message_count: {bag.message_count}",
              *_custom_data_lines(bag.custom_data, i), f"{i}ros_distro: {ROS_DISTRO}"]
    text = "\n".join(lines)
    return ("rosbag2_bagfile_information:\n" + text) if top_level else text


def _custom_data_lines(custom_data: Mapping[str, str], indent: str) -> list[str]:
    if not custom_data:
        return [f"{indent}custom_data: ~"]
    return [f"{indent}custom_data:"] + [f"{indent}  {json.dumps(str(k))}: {json.dumps(str(v))}"
                                        for k, v in custom_data.items()]


def write_metadata_file(directory: Path, bag: BagContents, durable: bool = True) -> None:
    """metadata.yaml, replaced atomically (a reader sees the old or the new file, whole);
    ``durable``: fsync'ed before the rename, so a power cut cannot leave it empty."""
    tmp = directory / "metadata.yaml.tmp"
    with tmp.open("w") as handle:
        handle.write(metadata_yaml(bag) + "\n")
        if durable:
            handle.flush()
            os.fsync(handle.fileno())
    tmp.replace(directory / "metadata.yaml")


def rosbag2_metadata_record(bag: BagContents) -> dict[str, str]:
    """The MCAP metadata record ``rosbag2`` rosbag2_storage_mcap writes at close."""
    return {"serialized_metadata": metadata_yaml(bag, top_level=False), "ROS_DISTRO": ROS_DISTRO}


class _Fsyncer:
    """fsync of one file in a thread of its own. A flush hands its chunk to the kernel,
    which is all a process's death needs, and goes on; the fsync that makes it survive a
    power cut waits on the disk here (146 ms once on this loaded machine) instead of in
    the recorder's drain."""

    def __init__(self, fd: int) -> None:
        self._fd = fd
        self._wanted = threading.Event()
        self._stopping = False
        self.slowest_s = 0.0
        self.error: OSError | None = None
        self._thread = threading.Thread(target=self._run, name="bag_fsync", daemon=True)
        self._thread.start()

    def request(self) -> None:
        self._wanted.set()

    def _run(self) -> None:
        while True:
            self._wanted.wait()
            self._wanted.clear()
            if self._stopping:
                return
            started = time.perf_counter()
            try:
                os.fsync(self._fd)
            except OSError as exc:  # kept for the writer's owner to report; the next may succeed
                self.error = exc
            self.slowest_s = max(self.slowest_s, time.perf_counter() - started)

    def stop(self) -> None:
        self._stopping = True
        self._wanted.set()
        self._thread.join()


@dataclass
class BagWriter:
    """Write one bag directory; ``close()`` finalises the MCAP file and metadata.yaml.

    A write, and ``flush_if_due()`` (the recorder calls it on every drain, for when no
    message comes), close the open chunk once its oldest message is ``flush_period_s``
    old, by ``clock`` (monotonic seconds).
    """

    directory: Path
    compression: str = "zstd"
    topics: dict[str, Topic] = field(default_factory=dict)
    custom_data: dict[str, str] = field(default_factory=dict)  # rosbag2's map<string, string>
    flush_period_s: float = FLUSH_PERIOD_S
    clock: Callable[[], float] = time.monotonic

    def __post_init__(self) -> None:
        self.directory = Path(self.directory)
        problem = bag_directory_problem(self.directory)
        if problem is not None:
            raise BagDirectoryError(problem)
        if self.compression not in ("zstd", "lz4", "none"):
            raise ValueError(f"compression must be zstd, lz4 or none, got {self.compression!r}")
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            self.file_name = f"{self.directory.resolve().name}_0.mcap"
            self._stream = open(self.directory / self.file_name, "xb")  # noqa: SIM115 (closed in close())
        except OSError as exc:
            raise BagDirectoryError(f"cannot create the bag {self.directory}: {exc.strerror}") from None
        # Released by the kernel when this process ends, however it ends: `recorder repair`
        # refuses a file whose lock is held (its recorder is still writing it).
        fcntl.flock(self._stream.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        compression = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                       "none": CompressionType.NONE}[self.compression]
        self._writer = Writer(self._stream, chunk_size=CHUNK_SIZE, compression=compression)
        self._writer.start(profile="ros2", library=LIBRARY)
        self._schemas: dict[str, int] = {}
        self.start_ns: int | None = None
        self.end_ns: int | None = None
        self.closed = False
        self.flushes = 0
        self.slowest_flush_s = 0.0  # wall time of the longest flush, in the caller's thread
        self._unflushed_since: float | None = None
        self._stream.flush()
        os.fsync(self._stream.fileno())  # header and metadata.yaml (custom_data) on disk at once
        write_metadata_file(self.directory, self.contents())
        self._fsyncer = _Fsyncer(self._stream.fileno())

    def add_topic(self, name: str, msg_type: str, qos: list[QosRecord]) -> Topic:
        if name in self.topics:
            return self.topics[name]
        schema_id = self._schemas.get(msg_type)
        if schema_id is None:
            schema_id = self._writer.register_schema(
                name=msg_type, encoding="ros2msg", data=full_definition(msg_type).encode())
            self._schemas[msg_type] = schema_id
        digest = type_hash(msg_type)
        offered = qos_yaml(qos)
        channel_id = self._writer.register_channel(
            topic=name, message_encoding="cdr", schema_id=schema_id,
            metadata={"offered_qos_profiles": offered, "topic_type_hash": digest})
        topic = Topic(name, msg_type, offered, channel_id, type_hash=digest)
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
        # Checked here too, not only between drains: a recorder catching up takes a backlog
        # for as long as messages keep coming, and its chunk must close on time meanwhile.
        now = self.clock()
        if self._unflushed_since is None:
            self._unflushed_since = now
        elif now - self._unflushed_since >= self.flush_period_s:
            self.flush()

    @property
    def message_count(self) -> int:
        return sum(t.count for t in self.topics.values())

    def contents(self) -> BagContents:
        return BagContents(self.file_name, tuple(self.topics.values()), self.start_ns, self.end_ns,
                           dict(self.custom_data))

    def metadata_yaml(self, top_level: bool = True) -> str:
        return metadata_yaml(self.contents(), top_level)

    def flush_if_due(self) -> bool:
        """Flush when the oldest message not on disk has waited ``flush_period_s``."""
        if self._unflushed_since is None or self.clock() - self._unflushed_since < self.flush_period_s:
            return False
        self.flush()
        return True

    def flush(self) -> None:
        """Close the open chunk and write it (with its message indexes) to the kernel, then
        rewrite metadata.yaml to describe exactly what the file now holds; the fsync
        follows in the writer's fsync thread."""
        if self.closed:
            return
        started = time.perf_counter()
        self._writer.flush()
        # metadata.yaml unsynced: a power cut may leave the previous one, which `recorder
        # repair` rewrites anyway; its fsync was a third of a flush's CPU.
        write_metadata_file(self.directory, self.contents(), durable=False)
        self._fsyncer.request()
        self.slowest_flush_s = max(self.slowest_flush_s, time.perf_counter() - started)
        self.flushes += 1
        self._unflushed_since = None

    @property
    def slowest_fsync_s(self) -> float:
        return self._fsyncer.slowest_s

    @property
    def fsync_error(self) -> OSError | None:
        """The last fsync that failed (EIO, ENOSPC on some file systems), if one did."""
        return self._fsyncer.error

    def close(self) -> None:
        """Finish the MCAP file (summary, indexes) and write metadata.yaml, atomically."""
        if self.closed:
            return
        self.closed = True
        self._fsyncer.stop()
        self._writer.add_metadata("rosbag2", rosbag2_metadata_record(self.contents()))
        self._writer.finish()
        self._stream.flush()
        os.fsync(self._stream.fileno())
        self._stream.close()
        write_metadata_file(self.directory, self.contents())
