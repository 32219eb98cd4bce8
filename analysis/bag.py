"""Streaming reader for rosbag2 bag directories (metadata.yaml + MCAP) and bare ``.mcap`` files.

Records are read front to back with the ``mcap`` package's stream reader, one chunk
at a time, so memory holds at most one decompressed chunk whatever the bag's length.
A file cut short (a recorder killed mid-run) is read up to its last complete chunk;
the cut is reported in :attr:`Bag.warnings`, not raised.
"""

from __future__ import annotations

import json
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import yaml
from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

MCAP_MAGIC = b"\x89MCAP0\r\n"
RECORD_SIZE_LIMIT = 1 << 30  # a larger record length is corruption, not data


class BagError(Exception):
    """A path that cannot be analysed; the message says which and why."""


@dataclass(frozen=True)
class Topic:
    name: str
    msgtype: str  # e.g. sensor_msgs/msg/JointState
    encoding: str  # message encoding, "cdr" for ROS 2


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

    def messages(self) -> Iterator[tuple[Topic, int, bytes]]:
        """(topic, log_time_ns, payload) in file order, chunk by chunk."""
        for path in self.files:
            yield from self._file_messages(path)

    def _file_messages(self, path: Path) -> Iterator[tuple[Topic, int, bytes]]:
        schemas: dict[int, str] = {}
        channels: dict[int, Topic] = {}
        with path.open("rb") as handle:
            reader = StreamReader(handle, emit_chunks=True, validate_crcs=True,
                                  record_size_limit=RECORD_SIZE_LIMIT)
            records = reader.records
            while True:
                try:
                    record = next(records)
                    inner = (breakup_chunk(record, validate_crc=True) if isinstance(record, Chunk)
                             else [record])
                except StopIteration:
                    break
                except (McapError, ValueError, EOFError, zlib.error, RuntimeError) as exc:
                    self._cut_short(path, exc)
                    break
                except Exception as exc:  # zstd/lz4 raise their own error types on a cut frame
                    if type(exc).__module__.split(".")[0] not in ("zstandard", "lz4", "_lz4", "backports"):
                        raise
                    self._cut_short(path, exc)
                    break
                if isinstance(record, Chunk):
                    self.complete_chunks += 1
                for item in inner:
                    if isinstance(item, Schema):
                        schemas[item.id] = item.name
                    elif isinstance(item, Channel):
                        topic = Topic(item.topic, schemas.get(item.schema_id, ""), item.message_encoding)
                        channels[item.id] = topic
                        self.topics.setdefault(item.topic, topic)
                    elif isinstance(item, Message):
                        topic = channels.get(item.channel_id)
                        if topic is None:
                            raise BagError(f"{path}: message on channel {item.channel_id} "
                                           "that was never declared (corrupt file)")
                        yield topic, item.log_time, item.data
                    elif isinstance(item, Metadata):
                        self._take_metadata(item)
                    elif isinstance(item, (DataEnd, Footer)):
                        pass

    def _take_metadata(self, record: Metadata) -> None:
        """rosbag2 stores its metadata.yaml in an MCAP metadata record named 'rosbag2'."""
        if record.name == "rosbag2" and "serialized_metadata" in record.metadata:
            try:
                info = yaml.safe_load(record.metadata["serialized_metadata"])
                info = info.get("rosbag2_bagfile_information", info)
            except (yaml.YAMLError, AttributeError):
                return
            if isinstance(info, dict):
                for key, value in _custom_data(info).items():
                    self.custom_data.setdefault(key, value)
            return
        for key, value in record.metadata.items():
            self.custom_data.setdefault(key, value)

    def _cut_short(self, path: Path, exc: Exception) -> None:
        self.truncated = True
        reason = str(exc) or type(exc).__name__
        self.warnings.append(f"{path.name}: file is truncated or corrupt after {self.complete_chunks} "
                             f"complete chunk(s) ({reason}); analysed up to the last complete chunk")


def _read_metadata(path: Path) -> dict:
    try:
        document = yaml.safe_load(path.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise BagError(f"{path}: cannot read ({exc})") from None
    except yaml.YAMLError as exc:
        raise BagError(f"{path}: not valid YAML ({exc})") from None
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
    return Bag(path, files, info, _custom_data(info), warnings)


def parse_custom_value(value):
    """custom_data values are strings; JSON ones (numbers, lists, true) are decoded."""
    if not isinstance(value, str):
        return value
    try:
        return json.loads(value)
    except ValueError:
        return value
