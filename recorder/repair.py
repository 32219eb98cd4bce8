"""Finish a bag its recorder did not finish (kill -9, a crash, a power cut).

``python -m recorder repair BAG``

What a dead recorder leaves (:mod:`recorder.bag`): the MCAP magic and header, whole
chunks each followed by its message indexes, perhaps one record cut mid-write, and no
summary or footer, so MCAP readers that start from the footer (``mcap``'s reader,
``rosbags``, rosbag2) refuse the file. The repair reads the file front to back and keeps
every record up to the last whole chunk whose CRC checks; the bytes after it (a cut
chunk) are moved, unchanged, to ``<file>.torn.<offset>`` beside it, never deleted. Then
it appends what the recorder's close would have written: the last chunk's message
indexes if they were cut, the ``rosbag2`` metadata record, DataEnd, the summary
(schemas, channels, statistics, chunk and metadata indexes, summary offsets) and the
footer. ``metadata.yaml`` is rewritten from what the file holds, with the
``custom_data`` it had. A finished file is left as it is (only a ``metadata.yaml`` that
disagrees with it is rewritten), so a second repair changes nothing. A file whose
recorder is still writing it (it holds the file's ``flock``) is refused.

No rclpy here.
"""

from __future__ import annotations

import argparse
import fcntl
import os
import struct
import sys
import zlib
from collections import Counter
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path

import yaml
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import get_chunk_data_stream

from .bag import BagContents, Topic, rosbag2_metadata_record, write_metadata_file

MAGIC = b"\x89MCAP0\r\n"
PREFIX = struct.Struct("<BQ")  # a record's opcode and content length
MESSAGE_PREFIX = struct.Struct("<HIQ")  # channel id, sequence, log time
# Records after the data section: meeting one means close() had begun writing its summary.
SUMMARY_OPCODES = frozenset({Opcode.DATA_END, Opcode.FOOTER, Opcode.CHUNK_INDEX, Opcode.STATISTICS,
                             Opcode.ATTACHMENT_INDEX, Opcode.METADATA_INDEX, Opcode.SUMMARY_OFFSET})


class RepairError(Exception):
    """A bag that cannot be repaired; the message names it and says why."""


class _Corrupt(Exception):
    """A record whose bytes do not parse (or whose CRC fails)."""


@dataclass
class _Record:
    offset: int
    opcode: int
    content: bytes
    end: int


def _read_record(handle, offset: int, size: int) -> _Record | None:
    """The whole record at ``offset``, or None if the file ends before it does."""
    if size - offset < PREFIX.size:
        return None
    handle.seek(offset)
    opcode, length = PREFIX.unpack(handle.read(PREFIX.size))
    end = offset + PREFIX.size + length
    if end > size:
        return None
    return _Record(offset, opcode, handle.read(length), end)


def _parse(record_type, content: bytes):
    try:
        return record_type.read(ReadDataStream(BytesIO(content)))
    except Exception as exc:  # bytes from disk: any failure to parse is corruption
        raise _Corrupt(f"unreadable {record_type.__name__} record ({type(exc).__name__})") from None


@dataclass
class _ChunkContents:
    chunk: Chunk
    schemas: list[Schema] = field(default_factory=list)
    channels: list[Channel] = field(default_factory=list)
    indexes: dict[int, MessageIndex] = field(default_factory=dict)  # the writer's order


def _read_chunk(record: _Record) -> _ChunkContents:
    """Decompress a chunk, check its CRC, and index its messages as the writer did."""
    chunk = _parse(Chunk, record.content)
    try:
        stream, length = get_chunk_data_stream(chunk, validate_crc=True)
    except Exception as exc:  # zstd/lz4/CRC errors come in each library's own type
        raise _Corrupt(f"chunk does not decompress or fails its CRC ({type(exc).__name__})") from None
    if length != chunk.uncompressed_size:
        raise _Corrupt(f"chunk holds {length} bytes, its header says {chunk.uncompressed_size}")
    data = stream.read(length) if length else b""
    contents = _ChunkContents(chunk)
    at = 0
    while at < length:
        if length - at < PREFIX.size:
            raise _Corrupt("a record cut inside the chunk")
        opcode, size = PREFIX.unpack_from(data, at)
        body = data[at + PREFIX.size: at + PREFIX.size + size]
        if len(body) != size:
            raise _Corrupt("a record cut inside the chunk")
        if opcode == Opcode.MESSAGE:
            if size < 22:
                raise _Corrupt(f"a message record of {size} bytes")
            channel_id, _, log_time = MESSAGE_PREFIX.unpack_from(body)
            contents.indexes.setdefault(channel_id, MessageIndex(channel_id, [])).records.append(
                (log_time, at))
        elif opcode == Opcode.SCHEMA:
            contents.schemas.append(_parse(Schema, body))
        elif opcode == Opcode.CHANNEL:
            contents.channels.append(_parse(Channel, body))
        at += PREFIX.size + size
    return contents


@dataclass
class _Scan:
    """What the data section holds, up to ``keep_end``."""

    size: int
    keep_end: int = 0
    stop: str = "the end of the file"
    complete: bool = False  # read from a valid summary: the recorder finished the file
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    counts: Counter = field(default_factory=Counter)
    start_ns: int | None = None
    end_ns: int | None = None
    chunk_indexes: list[ChunkIndex] = field(default_factory=list)
    metadata: list[tuple[MetadataIndex, Metadata]] = field(default_factory=list)
    attachment_indexes: list[AttachmentIndex] = field(default_factory=list)
    # The last chunk, when the file ends inside its message indexes: they are written anew.
    reindex: tuple[ChunkIndex, list[MessageIndex]] | None = None

    def take_times(self, log_times) -> None:
        for t in log_times:
            self.start_ns = t if self.start_ns is None else min(self.start_ns, t)
            self.end_ns = t if self.end_ns is None else max(self.end_ns, t)

    def take_chunk(self, contents: _ChunkContents) -> None:
        for schema in contents.schemas:
            self.schemas.setdefault(schema.id, schema)
        for channel in contents.channels:
            self.channels.setdefault(channel.id, channel)
        for channel_id, index in contents.indexes.items():
            self.counts[channel_id] += len(index.records)
            self.take_times(t for t, _ in index.records)

    @property
    def message_count(self) -> int:
        return sum(self.counts.values())


def _chunk_index(record: _Record, chunk: Chunk, offsets: dict[int, int], length: int) -> ChunkIndex:
    return ChunkIndex(message_start_time=chunk.message_start_time, message_end_time=chunk.message_end_time,
                      chunk_start_offset=record.offset, chunk_length=record.end - record.offset,
                      message_index_offsets=offsets, message_index_length=length,
                      compression=chunk.compression, compressed_size=len(chunk.data),
                      uncompressed_size=chunk.uncompressed_size)


def _scan(handle, size: int) -> _Scan:
    handle.seek(0)
    if handle.read(len(MAGIC)) != MAGIC:
        raise _Corrupt("it does not start with the MCAP magic bytes; not an MCAP file")
    header = _read_record(handle, len(MAGIC), size)
    if header is None or header.opcode != Opcode.HEADER:
        raise _Corrupt("its MCAP header is missing or cut: the recorder wrote nothing")
    _parse(Header, header.content)
    scan = _Scan(size)
    pos = header.end
    while True:
        record = _read_record(handle, pos, size)
        if record is None:
            if pos != size:
                scan.stop = f"a record cut at byte {pos}"
            break
        try:
            if record.opcode == Opcode.CHUNK:
                contents = _read_chunk(record)
                offsets, index_end = {}, record.end
                while (index := _read_record(handle, index_end, size)) is not None \
                        and index.opcode == Opcode.MESSAGE_INDEX:
                    try:
                        offsets[_parse(MessageIndex, index.content).channel_id] = index_end
                    except _Corrupt:
                        index = None  # as if the file ended here: the indexes are written anew
                        break
                    index_end = index.end
                scan.take_chunk(contents)
                if index is None and set(offsets) != set(contents.indexes):
                    scan.reindex = (_chunk_index(record, contents.chunk, {}, 0),
                                    list(contents.indexes.values()))
                    pos, scan.stop = record.end, "the last chunk's message indexes, cut"
                    break
                scan.chunk_indexes.append(
                    _chunk_index(record, contents.chunk, offsets, index_end - record.end))
                pos = index_end
                continue
            if record.opcode == Opcode.SCHEMA:
                schema = _parse(Schema, record.content)
                scan.schemas.setdefault(schema.id, schema)
            elif record.opcode == Opcode.CHANNEL:
                channel = _parse(Channel, record.content)
                scan.channels.setdefault(channel.id, channel)
            elif record.opcode == Opcode.MESSAGE:  # unchunked: counted, not indexed
                if len(record.content) < 22:
                    raise _Corrupt(f"a message record of {len(record.content)} bytes")
                channel_id, _, log_time = MESSAGE_PREFIX.unpack_from(record.content)
                scan.counts[channel_id] += 1
                scan.take_times([log_time])
            elif record.opcode == Opcode.METADATA:
                metadata = _parse(Metadata, record.content)
                scan.metadata.append((MetadataIndex(record.offset, record.end - record.offset,
                                                    metadata.name), metadata))
            elif record.opcode == Opcode.ATTACHMENT:
                a = _parse(Attachment, record.content)
                scan.attachment_indexes.append(AttachmentIndex(
                    offset=record.offset, length=record.end - record.offset, log_time=a.log_time,
                    create_time=a.create_time, data_size=len(a.data), name=a.name,
                    media_type=a.media_type))
            elif record.opcode in SUMMARY_OPCODES:
                scan.stop = "a summary the recorder had begun"
                break
            # any other record (an orphan message index, a future opcode) stays as it is
        except _Corrupt as exc:
            scan.stop = f"a corrupt record at byte {pos} ({exc})"
            break
        pos = record.end
    scan.keep_end = pos
    return scan


def _from_summary(handle, size: int) -> _Scan | None:
    """What a finished file holds, from its summary; None if it has no valid one."""
    try:
        reader = make_reader(handle)
        summary = reader.get_summary()
        if summary is None or summary.statistics is None:
            return None
        metadata = list(zip(summary.metadata_indexes, reader.iter_metadata(), strict=True))
    except (McapError, EOFError, ValueError, struct.error, OSError):
        return None
    stats = summary.statistics
    scan = _Scan(size, keep_end=size, stop="its footer", complete=True, schemas=dict(summary.schemas),
                 channels=dict(summary.channels), counts=Counter(stats.channel_message_counts),
                 chunk_indexes=list(summary.chunk_indexes), metadata=metadata)
    if stats.message_count:
        scan.start_ns, scan.end_ns = stats.message_start_time, stats.message_end_time
    return scan


def _summary_and_footer(scan: _Scan, bag: BagContents) -> bytes:
    """The bytes appended at ``scan.keep_end``: what close() writes after the last chunk."""
    base = scan.keep_end
    data = RecordBuilder()
    chunk_indexes = list(scan.chunk_indexes)
    if scan.reindex is not None:
        chunk_index, indexes = scan.reindex
        for index in indexes:
            chunk_index.message_index_offsets[index.channel_id] = base + data.count
            index.write(data)
        chunk_index.message_index_length = data.count
        chunk_indexes.append(chunk_index)
    metadata_indexes = [index for index, _ in scan.metadata]
    if not any(index.name == "rosbag2" for index in metadata_indexes):
        at = data.count
        Metadata("rosbag2", rosbag2_metadata_record(bag)).write(data)
        metadata_indexes.append(MetadataIndex(base + at, data.count - at, "rosbag2"))
    DataEnd(data_section_crc=0).write(data)  # 0: no data-section CRC, as the writer
    data_bytes = data.end()

    summary_start = base + len(data_bytes)
    summary = RecordBuilder()
    offsets = []
    statistics = Statistics(
        attachment_count=len(scan.attachment_indexes), channel_count=len(scan.channels),
        channel_message_counts=dict(scan.counts), chunk_count=len(chunk_indexes),
        message_count=scan.message_count, message_end_time=scan.end_ns or 0,
        message_start_time=scan.start_ns or 0, metadata_count=len(metadata_indexes),
        schema_count=len(scan.schemas))
    for opcode, records in ((Opcode.SCHEMA, [scan.schemas[k] for k in sorted(scan.schemas)]),
                            (Opcode.CHANNEL, [scan.channels[k] for k in sorted(scan.channels)]),
                            (Opcode.STATISTICS, [statistics]),
                            (Opcode.CHUNK_INDEX, chunk_indexes),
                            (Opcode.ATTACHMENT_INDEX, scan.attachment_indexes),
                            (Opcode.METADATA_INDEX, metadata_indexes)):
        if records:
            start = summary.count
            for record in records:
                record.write(summary)
            offsets.append(SummaryOffset(opcode, summary_start + start, summary.count - start))
    summary_offset_start = summary_start + summary.count
    for offset in offsets:
        offset.write(summary)
    summary_bytes = summary.end()
    # The footer's CRC covers the summary and the footer's fields before the CRC itself.
    crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start),
                     zlib.crc32(summary_bytes))
    footer = RecordBuilder()
    Footer(summary_start=summary_start, summary_offset_start=summary_offset_start,
           summary_crc=crc).write(footer)
    return data_bytes + summary_bytes + footer.end() + MAGIC


def _existing_metadata(directory: Path) -> dict | None:
    """metadata.yaml's ``rosbag2_bagfile_information``, None if there is none."""
    path = directory / "metadata.yaml"
    if not path.is_file():
        return None
    try:
        document = yaml.safe_load(path.read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise RepairError(f"{path} cannot be read ({type(exc).__name__}); move it away to repair "
                          "the bag without it (its custom_data would then be lost)") from None
    info = document.get("rosbag2_bagfile_information") if isinstance(document, dict) else None
    if not isinstance(info, dict):
        raise RepairError(f"{path} is not a rosbag2 metadata file (no rosbag2_bagfile_information); "
                          "move it away to repair the bag without it")
    return info


def _custom_data(info: dict | None, scan: _Scan) -> dict[str, str]:
    """From metadata.yaml, else from a ``rosbag2`` metadata record the recorder wrote."""
    raw = (info or {}).get("custom_data")
    if not raw:
        for _, record in scan.metadata:
            if record.name == "rosbag2":
                try:
                    serialized = yaml.safe_load(record.metadata.get("serialized_metadata", ""))
                    raw = serialized.get("custom_data") if isinstance(serialized, dict) else None
                except yaml.YAMLError:
                    raw = None
    return {str(k): str(v) for k, v in raw.items()} if isinstance(raw, dict) else {}


def _contents(file_name: str, scan: _Scan, custom_data: dict[str, str]) -> BagContents:
    topics = []
    for channel_id in sorted(scan.channels):
        channel = scan.channels[channel_id]
        schema = scan.schemas.get(channel.schema_id)
        topics.append(Topic(channel.topic, schema.name if schema else "", channel.metadata.get(
            "offered_qos_profiles", "[]"), channel_id, scan.counts.get(channel_id, 0),
            channel.metadata.get("topic_type_hash", "")))
    return BagContents(file_name, tuple(topics), scan.start_ns, scan.end_ns, custom_data)


def _agrees(info: dict | None, bag: BagContents) -> bool:
    if info is None:
        return False
    listed = {}
    for entry in info.get("topics_with_message_count") or []:
        if isinstance(entry, dict):
            listed[(entry.get("topic_metadata") or {}).get("name")] = entry.get("message_count")
    return (info.get("message_count") == bag.message_count
            and info.get("relative_file_paths") == [bag.file_name]
            and listed == {t.name: t.count for t in bag.topics})


def _mcap_file(directory: Path, info: dict | None) -> Path:
    names = (info or {}).get("relative_file_paths")
    files = ([directory / str(n) for n in names] if isinstance(names, list) and names
             else sorted(directory.glob("*.mcap")))
    if len(files) != 1:
        found = ", ".join(f.name for f in files) or "none"
        raise RepairError(f"{directory}: a bag of this recorder has one .mcap file, found {found}")
    if not files[0].is_file():
        raise RepairError(f"{directory}: metadata.yaml lists {files[0].name}, which does not exist")
    return files[0]


@dataclass
class RepairReport:
    bag: Path
    file: Path
    complete: bool  # the file was finished already
    messages: int
    topics: dict[str, int]
    duration_s: float
    chunks: int
    stop: str
    torn_bytes: int = 0
    torn_file: Path | None = None
    metadata_rewritten: bool = False

    def lines(self) -> list[str]:
        kept = (f"{self.messages} messages over {self.duration_s:.3f} s in {self.chunks} chunk(s): "
                + ", ".join(f"{name} {count}" for name, count in self.topics.items()))
        if self.complete:
            rewrote = ("; metadata.yaml rewritten to match it" if self.metadata_rewritten
                       else "; nothing changed")
            return [f"{self.bag}: {self.file.name} is complete ({kept}){rewrote}"]
        lines = [f"repaired {self.bag}: {self.file.name} kept {kept}",
                 f"  read up to {self.stop}; summary, indexes and footer written; metadata.yaml rewritten"]
        if self.torn_bytes:
            lines.append(f"  {self.torn_bytes} bytes after the last whole chunk (not readable as records) "
                         f"moved to {self.torn_file.name}")
        return lines


def repair_bag(path) -> RepairReport:
    directory = Path(path)
    if not directory.is_dir():
        what = "no such directory" if not directory.exists() else "not a directory (give the bag directory)"
        raise RepairError(f"{directory}: {what}")
    info = _existing_metadata(directory)
    file = _mcap_file(directory, info)
    try:
        handle = file.open("r+b")
    except OSError as exc:
        raise RepairError(f"{file}: cannot open it for writing ({exc.strerror})") from None
    with handle:
        try:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RepairError(f"{file} is locked by the recorder still writing it; repair a bag once "
                              "its recorder has stopped") from None
        size = os.fstat(handle.fileno()).st_size
        if size == 0:
            raise RepairError(f"{file} is empty: the recorder died before it wrote anything")
        try:
            scan = _from_summary(handle, size) or _scan(handle, size)
        except _Corrupt as exc:
            raise RepairError(f"{file}: {exc}") from None
        bag = _contents(file.name, scan, _custom_data(info, scan))
        report = RepairReport(directory, file, scan.complete, bag.message_count,
                              {t.name: t.count for t in bag.topics},
                              ((bag.end_ns - bag.start_ns) / 1e9) if bag.start_ns is not None else 0.0,
                              len(scan.chunk_indexes) + (scan.reindex is not None), scan.stop)
        if scan.complete:
            if not _agrees(info, bag):
                write_metadata_file(directory, bag)
                report.metadata_rewritten = True
            return report
        if scan.keep_end < size:
            handle.seek(scan.keep_end)
            torn = handle.read(size - scan.keep_end)
            report.torn_bytes = len(torn)
            report.torn_file = file.with_name(f"{file.name}.torn.{scan.keep_end}")
            with report.torn_file.open("wb") as out:
                out.write(torn)
                out.flush()
                os.fsync(out.fileno())
        appended = _summary_and_footer(scan, bag)
        handle.truncate(scan.keep_end)
        handle.seek(scan.keep_end)
        handle.write(appended)
        handle.flush()
        os.fsync(handle.fileno())
    write_metadata_file(directory, bag)
    report.metadata_rewritten = True
    return report


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m recorder repair",
        description="Finish a bag whose recorder died: keep every whole chunk, write the MCAP "
                    "summary and footer and metadata.yaml, so MCAP and rosbag2 readers open it.")
    parser.add_argument("bag", type=Path, help="the bag directory (metadata.yaml and <name>_0.mcap)")
    args = parser.parse_args(argv)
    try:
        report = repair_bag(args.bag)
    except RepairError as exc:
        print(f"recorder repair: error: {exc}", file=sys.stderr)
        return 2
    print("\n".join(report.lines()))
    return 0
