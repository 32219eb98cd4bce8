"""Columnar reader for rosbag2 bag directories (metadata.yaml + MCAP) and bare ``.mcap`` files.

A file is read front to back one record at a time, so memory holds at most one
decompressed chunk whatever the bag's length. A chunk is decompressed (zstd, lz4 or
none), its CRC checked, and its records located by one compiled loop; what comes out
is not one object per message but, per channel, the arrays of where each message's
payload sits in the chunk (:class:`ChunkMessages`), for the contract's batch decoders
(:mod:`stack_contract.samples`). Messages written outside chunks are collected into
chunks of their own.

A file cut short (a recorder killed mid-run) is read up to its last complete chunk;
the cut is reported in :attr:`Bag.warnings`, not raised. A stack recorded in a namespace
(``/leg1/joint_states`` ...) is read under the stack topics' root names (``/joint_states``),
its namespace in :attr:`Bag.namespace`. The records (MCAP
specification, version 0): an 8-byte magic, then records of ``opcode u8, length u64,
content``; integers little endian, strings ``u32 length + UTF-8``.
"""

from __future__ import annotations

import json
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
from numba import njit

from prosthesis_core.text_file import read_text, yaml_problem
from stack_contract.names import bag_namespace, namespace_of, root_name

MCAP_MAGIC = b"\x89MCAP0\r\n"
RECORD_SIZE_LIMIT = 1 << 30  # a larger record length is corruption, not data
LOOSE_MESSAGES_CHUNK = 1 << 20  # bytes of messages outside chunks collected into one

# Record opcodes.
HEADER, FOOTER, SCHEMA, CHANNEL, MESSAGE, CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
METADATA, DATA_END = 0x0C, 0x0F
MESSAGE_PREFIX = 22  # channel_id u16, sequence u32, log_time u64, publish_time u64

_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_CHUNK_HEAD = struct.Struct("<QQQI")  # message start and end time, uncompressed size and CRC


class BagError(Exception):
    """A path that cannot be analysed; the message says which and why."""


class _Corrupt(Exception):
    """A record that cannot be what it claims: the file is read up to here."""


@dataclass(frozen=True)
class Topic:
    name: str
    msgtype: str  # e.g. sensor_msgs/msg/JointState
    encoding: str  # message encoding, "cdr" for ROS 2


@dataclass
class ChannelMessages:
    """The messages of one channel in one chunk, in file order."""

    topic: Topic
    offsets: np.ndarray  # (n,) int64: payload i is buffer[offsets[i]:offsets[i] + lengths[i]]
    lengths: np.ndarray  # (n,) int64
    log_times: np.ndarray  # (n,) int64, ns


@dataclass
class ChunkMessages:
    buffer: np.ndarray  # the decompressed chunk, uint8
    channels: list[ChannelMessages]

    def payload(self, channel: ChannelMessages, i: int) -> bytes:
        start = int(channel.offsets[i])
        return self.buffer[start:start + int(channel.lengths[i])].tobytes()


@dataclass
class Bag:
    """A bag on disk: its MCAP files, its metadata and what reading it found."""

    path: Path
    files: list[Path]
    metadata: dict = field(default_factory=dict)  # rosbag2_bagfile_information, or {}
    custom_data: dict = field(default_factory=dict)  # metadata.yaml custom_data + MCAP metadata
    warnings: list[str] = field(default_factory=list)
    topics: dict[str, Topic] = field(default_factory=dict)  # filled while reading
    complete_chunks: int = 0
    truncated: bool = False
    bytes_read: int = 0  # of the files, so far (a reader's progress)
    namespace: str | None = None  # the stack's namespace ('/' at the root); None: not seen yet

    @property
    def size_bytes(self) -> int:
        return sum(f.stat().st_size for f in self.files)

    def chunks(self) -> Iterator[ChunkMessages]:
        """Every chunk's messages, located by channel, in file order."""
        for path in self.files:
            yield from _FileReader(self, path).chunks()

    def raw_chunks(self) -> Iterator[bytes]:
        """Every chunk decompressed and nothing more (no CRC, no records): the floor of
        what reading this bag costs."""
        for path in self.files:
            yield from _FileReader(self, path).raw_chunks()

    def messages(self) -> Iterator[tuple[Topic, int, bytes]]:
        """(topic, log_time_ns, payload) one at a time in file order (slow: for tools and tests)."""
        for chunk in self.chunks():
            entries = sorted((int(ch.offsets[i]), n, i) for n, ch in enumerate(chunk.channels)
                             for i in range(len(ch.offsets)))
            for _, n, i in entries:
                channel = chunk.channels[n]
                yield channel.topic, int(channel.log_times[i]), chunk.payload(channel, i)

    def take_metadata(self, name: str, values: dict[str, str]) -> None:
        """rosbag2 stores its metadata.yaml in an MCAP metadata record named 'rosbag2'."""
        if name == "rosbag2" and "serialized_metadata" in values:
            try:
                info = yaml.safe_load(values["serialized_metadata"])
                info = info.get("rosbag2_bagfile_information", info)
            except (yaml.YAMLError, AttributeError):
                return
            if isinstance(info, dict):
                for key, value in _custom_data(info).items():
                    self.custom_data.setdefault(key, value)
            return
        for key, value in values.items():
            self.custom_data.setdefault(key, value)

    def cut_short(self, path: Path, reason: str) -> None:
        self.truncated = True
        self.warnings.append(f"{path.name}: file is truncated or corrupt after {self.complete_chunks} "
                             f"complete chunk(s) ({reason}); analysed up to the last complete chunk")


class _FileReader:
    """One MCAP file's data section, record by record."""

    def __init__(self, bag: Bag, path: Path) -> None:
        self.bag = bag
        self.path = path
        self.schemas: dict[int, str] = {}
        self.channels: dict[int, Topic] = {}

    def _records(self, handle, wanted: frozenset):
        """(opcode, content) of the data section's records in ``wanted``; the others are
        skipped unread. Stops at the data end, the footer, the end of the file or a cut."""
        size = self.path.stat().st_size
        handle.seek(len(MCAP_MAGIC))
        pos = len(MCAP_MAGIC)
        while True:
            head = handle.read(9)
            if len(head) == 0 and pos == size:
                self.bag.cut_short(self.path, "the file ends without its data-end record")
                return
            if len(head) < 9:
                self.bag.cut_short(self.path, f"a record header cut at byte {pos}")
                return
            opcode, length = head[0], _U64.unpack_from(head, 1)[0]
            if length > RECORD_SIZE_LIMIT or pos + 9 + length > size:
                self.bag.cut_short(self.path, f"a record of {length} bytes at byte {pos} runs past the "
                                   f"end of the file ({size} bytes)" if length <= RECORD_SIZE_LIMIT else
                                   f"a record length of {length} bytes at byte {pos}")
                return
            if opcode in (DATA_END, FOOTER):
                return
            if opcode in wanted:
                content = handle.read(length)
            else:
                handle.seek(length, 1)
            pos += 9 + length
            self.bag.bytes_read += 9 + length
            if opcode in wanted:
                yield opcode, content

    def raw_chunks(self) -> Iterator[bytes]:
        with self.path.open("rb") as handle:
            for _opcode, content in self._records(handle, frozenset({CHUNK})):
                try:
                    yield _decompress(content, validate_crc=False)
                except _Corrupt as exc:
                    self.bag.cut_short(self.path, str(exc))
                    return

    def chunks(self) -> Iterator[ChunkMessages]:
        loose = bytearray()  # messages written outside chunks
        with self.path.open("rb") as handle:
            wanted = frozenset({SCHEMA, CHANNEL, MESSAGE, CHUNK, METADATA})
            for opcode, content in self._records(handle, wanted):
                if opcode == MESSAGE:
                    loose += bytes([MESSAGE]) + _U64.pack(len(content)) + content
                    if len(loose) >= LOOSE_MESSAGES_CHUNK:
                        yield self._located(np.frombuffer(bytes(loose), dtype=np.uint8))
                        loose.clear()
                    continue
                if loose:
                    yield self._located(np.frombuffer(bytes(loose), dtype=np.uint8))
                    loose.clear()
                try:
                    if opcode == CHUNK:
                        buffer = np.frombuffer(_decompress(content, validate_crc=True), dtype=np.uint8)
                        located = self._located(buffer)
                    else:
                        self._take_record(opcode, content)
                        continue
                except _Corrupt as exc:
                    self.bag.cut_short(self.path, str(exc))
                    return
                self.bag.complete_chunks += 1
                yield located
        if loose:
            yield self._located(np.frombuffer(bytes(loose), dtype=np.uint8))

    def _take_record(self, opcode: int, content: bytes) -> None:
        try:
            if opcode == SCHEMA:
                schema_id = _U16.unpack_from(content, 0)[0]
                self.schemas[schema_id] = _string(content, 2)[0]
            elif opcode == CHANNEL:
                channel_id, schema_id = struct.unpack_from("<HH", content, 0)
                topic, at = _string(content, 4)
                encoding, _ = _string(content, at)
                if self.bag.namespace is None:
                    self.bag.namespace = namespace_of(topic)
                topic = root_name(topic, self.bag.namespace or "/")
                found = Topic(topic, self.schemas.get(schema_id, ""), encoding)
                self.channels[channel_id] = found
                self.bag.topics.setdefault(topic, found)
            elif opcode == METADATA:
                name, at = _string(content, 0)
                self.bag.take_metadata(name, _string_map(content, at))
        except (struct.error, UnicodeDecodeError, IndexError) as exc:
            raise _Corrupt(f"an unreadable record (opcode {opcode:#04x}: {exc})") from None

    def _located(self, buffer: np.ndarray) -> ChunkMessages:
        """The chunk's records found (schemas and channels taken in), its messages by channel."""
        n = buffer.size // 9 + 1
        others = np.empty((n, 3), dtype=np.int64)
        messages = np.empty((n, 4), dtype=np.int64)  # channel id, log time, payload start, length
        n_others, n_messages, error_at = _scan_records(buffer, others, messages)
        if error_at >= 0:
            raise _Corrupt(f"a record cut or too short at byte {error_at} of a chunk")
        for opcode, start, length in others[:n_others]:
            if opcode in (SCHEMA, CHANNEL, METADATA):
                self._take_record(int(opcode), buffer[start:start + length].tobytes())
        messages = messages[:n_messages]
        ids = messages[:, 0]
        order = np.argsort(ids, kind="stable")  # by channel, file order within each
        counts = np.bincount(ids)
        channels = []
        end = 0
        for channel_id in np.flatnonzero(counts):
            topic = self.channels.get(int(channel_id))
            if topic is None:
                raise BagError(f"{self.path}: message on channel {channel_id} that was never declared "
                               "(corrupt file)")
            rows = messages[order[end:end + counts[channel_id]]]
            end += counts[channel_id]
            channels.append(ChannelMessages(topic, rows[:, 2], rows[:, 3], rows[:, 1]))
        return ChunkMessages(buffer, channels)


def _string(content: bytes, at: int) -> tuple[str, int]:
    length = _U32.unpack_from(content, at)[0]
    end = at + 4 + length
    if end > len(content):
        raise IndexError(f"a string of {length} bytes at {at} past the record's end")
    return content[at + 4:end].decode("utf-8"), end


def _string_map(content: bytes, at: int) -> dict[str, str]:
    size = _U32.unpack_from(content, at)[0]
    at += 4
    end = at + size
    out = {}
    while at < end:
        key, at = _string(content, at)
        out[key], at = _string(content, at)
    return out


def _decompress(content: bytes, validate_crc: bool) -> bytes:
    """A chunk record's records, decompressed and (``validate_crc``) checked."""
    try:
        _start, _end, size, crc = _CHUNK_HEAD.unpack_from(content, 0)
        compression, at = _string(content, _CHUNK_HEAD.size)
        length = _U64.unpack_from(content, at)[0]
    except (struct.error, UnicodeDecodeError, IndexError) as exc:
        raise _Corrupt(f"an unreadable chunk header ({exc})") from None
    data = content[at + 8:at + 8 + length]
    if len(data) != length:
        raise _Corrupt(f"a chunk's records are {len(data)} bytes, its header says {length}")
    try:
        if compression == "zstd":
            import zstandard

            records = zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
        elif compression == "lz4":
            import lz4.frame

            records = lz4.frame.decompress(data)
        elif compression == "":
            records = data
        else:
            raise _Corrupt(f"a chunk compressed with {compression!r} (zstd, lz4 or none are read)")
    except _Corrupt:
        raise
    except Exception as exc:  # zstandard.ZstdError, RuntimeError of lz4: a cut or garbled frame
        raise _Corrupt(f"a chunk that does not decompress ({type(exc).__name__}: {exc})") from None
    if len(records) != size:
        raise _Corrupt(f"a chunk decompressed to {len(records)} bytes, its header says {size}")
    if validate_crc and crc != 0 and zlib.crc32(records) != crc:
        raise _Corrupt("a chunk whose CRC does not match its records")
    return records


@njit(cache=True, nogil=True)
def _scan_records(buffer, others, messages):  # pragma: no cover (compiled)
    """Locate the records of a chunk: messages (channel, log time, payload start and
    length) and the others (opcode, content start, length). Returns the two counts and
    the offset of a record that is cut or too short (−1 when there is none)."""
    size = buffer.size
    pos = 0
    n_others = 0
    n_messages = 0
    while pos < size:
        if size - pos < 9:
            return n_others, n_messages, pos
        length = np.int64(0)
        for b in range(8):
            length |= np.int64(buffer[pos + 1 + b]) << (8 * b)
        start = pos + 9
        if length < 0 or length > size - start:
            return n_others, n_messages, pos
        if buffer[pos] == 0x05:
            if length < 22:
                return n_others, n_messages, pos
            log_time = np.int64(0)
            for b in range(8):
                log_time |= np.int64(buffer[start + 6 + b]) << (8 * b)
            messages[n_messages, 0] = np.int64(buffer[start]) | (np.int64(buffer[start + 1]) << 8)
            messages[n_messages, 1] = log_time
            messages[n_messages, 2] = start + 22
            messages[n_messages, 3] = length - 22
            n_messages += 1
        else:
            others[n_others, 0] = buffer[pos]
            others[n_others, 1] = start
            others[n_others, 2] = length
            n_others += 1
        pos = start + length
    return n_others, n_messages, -1


def _read_metadata(path: Path) -> dict:
    try:
        document = yaml.safe_load(read_text(path, BagError))
    except yaml.YAMLError as exc:
        raise BagError(f"{path}: not valid YAML: {yaml_problem(exc)}") from None
    info = document.get("rosbag2_bagfile_information") if isinstance(document, dict) else None
    if not isinstance(info, dict):
        raise BagError(f"{path}: no 'rosbag2_bagfile_information' mapping; not a rosbag2 metadata file")
    return info


def _check_mcap(path: Path) -> None:
    try:
        with path.open("rb") as handle:
            magic = handle.read(len(MCAP_MAGIC))
    except OSError as exc:
        raise BagError(f"{path}: cannot read ({exc.strerror})") from None
    if magic != MCAP_MAGIC:
        raise BagError(f"{path}: not an MCAP file (it does not start with the MCAP magic bytes)")


def _custom_data(info: dict) -> dict:
    raw = info.get("custom_data") or {}
    return {str(k): v for k, v in raw.items()} if isinstance(raw, dict) else {}


def open_bag(path) -> Bag:
    """A bag directory (metadata.yaml + .mcap files) or a bare .mcap file."""
    path = Path(path)
    if not path.exists():
        raise BagError(f"{path}: no such file or directory")
    if path.is_file():
        _check_mcap(path)
        return Bag(path, [path])
    if not path.is_dir():
        raise BagError(f"{path}: neither a bag directory nor an .mcap file")
    meta_path = path / "metadata.yaml"
    warnings: list[str] = []
    info: dict = {}
    if meta_path.is_file():
        info = _read_metadata(meta_path)
        storage = info.get("storage_identifier")
        if storage not in (None, "mcap"):
            raise BagError(f"{meta_path}: storage '{storage}' is not supported (only mcap)")
        names = info.get("relative_file_paths") or []
        files = [path / str(name) for name in names]
        missing = [str(f) for f in files if not f.is_file()]
        if missing:
            raise BagError(f"{meta_path}: lists file(s) that do not exist: {', '.join(missing)}")
        if not files:
            raise BagError(f"{meta_path}: lists no data files")
    else:
        files = sorted(path.glob("*.mcap"))
        if not files:
            raise BagError(f"{path}: not a bag (no metadata.yaml and no .mcap file in it)")
        warnings.append(f"{path}: no metadata.yaml (recorder not closed cleanly?); reading "
                        f"{', '.join(f.name for f in files)}")
    for f in files:
        _check_mcap(f)
    namespace = None
    declared = info.get("topics_with_message_count")
    if isinstance(declared, list):
        entries = [e.get("topic_metadata") for e in declared if isinstance(e, dict)]
        entries = [m for m in entries if isinstance(m, dict) and isinstance(m.get("name"), str)]
        try:
            namespace = bag_namespace(m["name"] for m in entries)
        except ValueError as exc:
            raise BagError(f"{meta_path}: {exc}; analyse one leg's bag at a time") from None
        for m in entries:
            m["name"] = root_name(m["name"], namespace)
    return Bag(path, files, info, _custom_data(info), warnings, namespace=namespace)


def parse_custom_value(value):
    """custom_data values are strings; JSON ones (numbers, lists, true) are decoded."""
    if not isinstance(value, str):
        return value
    try:
        return json.loads(value)
    except ValueError:
        return value
