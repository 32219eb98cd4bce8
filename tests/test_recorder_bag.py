"""The bag writer survives its process, and `recorder repair` finishes what it left.

A writer process is killed with SIGKILL after a known number of messages; what it had
flushed (every chunk once its oldest message was ``flush_period_s`` old) must all come
back after the repair, in the ``mcap`` reader (summary, indexes, CRCs), ``rosbags`` and
the stack's own analysis reader; nothing older than the flush period may be lost. Files
cut at every kind of offset (inside a chunk, between a chunk and its indexes, inside the
summary of a close that did not finish) repair to the whole chunks before the cut. No
ROS here: the writer's clock is a counter, so which messages were flushed is exact.
"""

from __future__ import annotations

import os
import random
import shutil
import signal
import subprocess
import sys
import zlib
from pathlib import Path

import pytest
import yaml
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader

from analysis.bag import open_bag
from recorder.bag import BagDirectoryError, BagWriter, bag_directory_problem
from recorder.repair import RepairError, repair_bag

ROOT = Path(__file__).resolve().parent.parent
CLOCK_HZ = 1024  # samples per second of the writer's clock (binary fractions: exact sums)
PERIOD_S = 0.25
T0_NS = 1_700_000_000_000_000_000
CHILD = r"""
import sys, time
from recorder.bag import BagWriter
n, period, path = int(sys.argv[1]), float(sys.argv[2]), sys.argv[3]
clock = [0.0]
bag = BagWriter(path, custom_data={"scale": "1.0", "params": "paper_gains.yaml"},
                flush_period_s=period, clock=lambda: clock[0])
joint = bag.add_topic("/joint_states", "sensor_msgs/msg/JointState", [])
grf = bag.add_topic("/grf", "geometry_msgs/msg/WrenchStamped", [])
for k in range(n):
    clock[0] = k / 1024
    t = 1_700_000_000_000_000_000 + k * 1_000_000
    if k % 2 == 0:
        bag.write(grf, k.to_bytes(4, "little") + bytes(60), t, t - 30_000)
    bag.write(joint, k.to_bytes(4, "little") + bytes(196), t + 1000, t - 40_000)
    bag.flush_if_due()
print(bag.flushes, flush=True)
time.sleep(120)
"""


def child_writes(n: int):
    """The child's writes in order, as (its clock in s, topic, sample)."""
    for k in range(n):
        if k % 2 == 0:
            yield k / CLOCK_HZ, "/grf", k
        yield k / CLOCK_HZ, "/joint_states", k


def chunks_on_disk(n: int, period_s: float = PERIOD_S) -> list[dict[str, list[int]]]:
    """The chunks the flush rule makes of the child's writes: a write closes the chunk once
    the chunk's first write is ``period_s`` old. The open chunk at the end is not on disk."""
    chunks, chunk, since = [], {"/joint_states": [], "/grf": []}, None
    for clock, topic, k in child_writes(n):
        chunk[topic].append(k)
        if since is None:
            since = clock
        elif clock - since >= period_s:
            chunks.append(chunk)
            chunk, since = {"/joint_states": [], "/grf": []}, None
    return chunks


def kept_of(chunks) -> dict[str, list[int]]:
    return {topic: [k for chunk in chunks for k in chunk[topic]] for topic in ("/joint_states", "/grf")}


def killed_writer(path: Path, n: int, period_s: float = PERIOD_S) -> int:
    """Write ``n`` samples in a child process, then SIGKILL it; returns its flush count."""
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(n), str(period_s), str(path)],
                             stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        flushes = int(child.stdout.readline())
    finally:
        os.kill(child.pid, signal.SIGKILL)
        child.wait()
        child.stdout.close()
    return flushes


def samples(payloads) -> list[int]:
    return [int.from_bytes(p[:4], "little") for p in payloads]


def read_everywhere(bag: Path) -> dict[str, list[int]]:
    """Sample numbers per topic, checked equal in mcap, rosbags and the analysis reader."""
    mcap_file = next(bag.glob("*.mcap"))
    with mcap_file.open("rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        by_mcap: dict[str, list[bytes]] = {}
        for _, channel, message in reader.iter_messages(log_time_order=False):
            by_mcap.setdefault(channel.topic, []).append(message.data)
    assert summary.statistics.message_count == sum(len(v) for v in by_mcap.values())
    data = mcap_file.read_bytes()
    footer = len(data) - 8 - 29  # the footer record (opcode, length, 3 fields) before the magic
    summary_start = int.from_bytes(data[footer + 9: footer + 17], "little")
    crc = int.from_bytes(data[footer + 25: footer + 29], "little")
    assert crc == zlib.crc32(data[summary_start: footer + 25])  # the spec's summary CRC
    with AnyReader([bag]) as reader:
        by_rosbags: dict[str, list[bytes]] = {}
        for connection, _, data in reader.messages():
            by_rosbags.setdefault(connection.topic, []).append(bytes(data))
        assert {c.topic: c.msgcount for c in reader.connections} == {t: len(v) for t, v in by_mcap.items()}
    opened = open_bag(bag)
    by_analysis: dict[str, list[bytes]] = {}
    for topic, _, data in opened.messages():
        by_analysis.setdefault(topic.name, []).append(bytes(data))
    assert not opened.truncated and not opened.warnings, opened.warnings
    assert by_mcap == by_rosbags == by_analysis
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["message_count"] == summary.statistics.message_count
    return {topic: samples(v) for topic, v in by_mcap.items()}


def test_a_killed_writer_loses_only_what_it_had_not_flushed(tmp_path):
    bag = tmp_path / "bag"
    n = 2345
    flushes = killed_writer(bag, n)
    with pytest.raises(Exception, match="magic"):  # what a dead recorder leaves: no footer
        AnyReader([bag]).open()
    report = repair_bag(bag)
    kept = read_everywhere(bag)
    chunks = chunks_on_disk(n)
    assert flushes == len(chunks) == report.chunks
    assert kept == kept_of(chunks)  # exactly what the rule had flushed, in order
    assert kept["/joint_states"] == list(range(len(kept["/joint_states"])))
    assert n - len(kept["/joint_states"]) <= PERIOD_S * CLOCK_HZ + 1  # the bound: one flush period
    assert not report.complete and report.torn_bytes == 0
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["custom_data"] == {"scale": "1.0", "params": "paper_gains.yaml"}
    assert meta["starting_time"]["nanoseconds_since_epoch"] == T0_NS


def test_metadata_yaml_is_written_at_start_and_kept_true_at_every_flush(tmp_path):
    clock = [0.0]
    writer = BagWriter(tmp_path / "bag", custom_data={"mode": "lockstep"}, flush_period_s=0.25,
                       clock=lambda: clock[0])

    def metadata():
        return yaml.safe_load((tmp_path / "bag" / "metadata.yaml").read_text())["rosbag2_bagfile_information"]

    assert metadata()["message_count"] == 0 and metadata()["custom_data"] == {"mode": "lockstep"}
    topic = writer.add_topic("/joint_states", "sensor_msgs/msg/JointState", [])
    writer.write(topic, bytes(8), 10, 10)
    clock[0] = 0.125
    assert not writer.flush_if_due() and metadata()["message_count"] == 0
    clock[0] = 0.25
    assert writer.flush_if_due() and metadata()["message_count"] == 1
    assert not writer.flush_if_due()  # nothing new: no empty flush
    writer.write(topic, bytes(8), 20, 20)
    writer.close()
    assert metadata()["message_count"] == 2 and metadata()["duration"]["nanoseconds"] == 10


def unfinished_copy(tmp_path: Path, name: str) -> Path:
    """A bag as a killed recorder leaves it (made once per test, copied per cut)."""
    source = tmp_path / "source"
    if not source.exists():
        killed_writer(source, 1500)
    bag = tmp_path / name
    shutil.copytree(source, bag)
    return bag


def records(path: Path) -> list[tuple[int, int, int]]:
    """(start, opcode, end) of each whole top-level record of an unfinished MCAP file."""
    data = path.read_bytes()
    found, at = [], 8
    while at + 9 <= len(data):
        end = at + 9 + int.from_bytes(data[at + 1: at + 9], "little")
        if end > len(data):
            break
        found.append((at, data[at], end))
        at = end
    return found


def test_a_file_cut_anywhere_repairs_to_the_whole_chunks_before_the_cut(tmp_path):
    whole = unfinished_copy(tmp_path, "whole")
    mcap = next(whole.glob("*.mcap"))
    layout = records(mcap)
    ends = [end for _, _, end in layout]
    rng = random.Random(20151028)
    cuts = sorted(c for c in {*ends, *(e - 1 for e in ends), *(e + 5 for e in ends[:-1]),
                              *rng.sample(range(ends[0], mcap.stat().st_size), 20)} if c >= ends[0])
    for i, cut in enumerate(cuts):
        whole_chunks = sum(1 for _, opcode, end in layout if opcode == 0x06 and end <= cut)
        bag = unfinished_copy(tmp_path, f"cut{i}")
        file = next(bag.glob("*.mcap"))
        original = file.read_bytes()
        with file.open("r+b") as f:
            f.truncate(cut)
        report = repair_bag(bag)
        kept = read_everywhere(bag)
        # Every chunk that ended before the cut, whole and in order; nothing after it.
        expected = kept_of(chunks_on_disk(1500)[:whole_chunks])
        assert {t: kept.get(t, []) for t in expected} == expected, cut
        assert report.chunks == whole_chunks
        if report.torn_bytes:
            assert report.torn_file.read_bytes() == original[cut - report.torn_bytes:cut]
        assert repair_bag(bag).complete  # a second repair finds the file finished
        shutil.rmtree(bag)


def test_cut_message_indexes_of_the_last_chunk_are_written_anew(tmp_path):
    bag = unfinished_copy(tmp_path, "bag")
    file = next(bag.glob("*.mcap"))
    # The file ends: chunk, its /joint_states index, its /grf index. Cut inside the last.
    assert [opcode for _, opcode, _ in records(file)[-3:]] == [0x06, 0x07, 0x07]
    with file.open("r+b") as f:
        f.truncate(records(file)[-1][2] - 3)
    report = repair_bag(bag)
    assert "message indexes" in report.stop
    kept = read_everywhere(bag)
    assert kept == kept_of(chunks_on_disk(1500)[:report.chunks])  # the last chunk whole
    assert report.chunks == sum(1 for _, opcode, _ in records(file) if opcode == 0x06)


def test_a_chunk_that_fails_its_crc_is_cut_and_kept_aside(tmp_path):
    bag = unfinished_copy(tmp_path, "bag")
    file = next(bag.glob("*.mcap"))
    chunks = [(start, end) for start, opcode, end in records(file) if opcode == 0x06]
    start, end = chunks[-1]
    size = file.stat().st_size
    with file.open("r+b") as f:  # one byte of the last chunk's compressed data flipped
        f.seek((start + end) // 2)
        byte = f.read(1)
        f.seek((start + end) // 2)
        f.write(bytes([byte[0] ^ 0xFF]))
    report = repair_bag(bag)
    assert f"a corrupt record at byte {start}" in report.stop
    assert report.torn_bytes == size - start and report.chunks == len(chunks) - 1
    assert read_everywhere(bag) == kept_of(chunks_on_disk(1500)[:len(chunks) - 1])


def test_a_close_that_died_in_its_summary_is_finished_without_a_second_metadata_record(tmp_path):
    bag = tmp_path / "bag"
    writer = BagWriter(bag, custom_data={"scale": "0.7"})
    topic = writer.add_topic("/joint_states", "sensor_msgs/msg/JointState", [])
    for k in range(500):
        writer.write(topic, k.to_bytes(4, "little") + bytes(20), T0_NS + k, T0_NS + k)
    writer.close()
    file = next(bag.glob("*.mcap"))
    with file.open("r+b") as f:
        f.truncate(file.stat().st_size - 100)  # inside the summary
    (bag / "metadata.yaml").unlink()  # and metadata.yaml never written
    report = repair_bag(bag)
    assert "summary" in report.stop
    assert read_everywhere(bag)["/joint_states"] == list(range(500))
    with file.open("rb") as f:
        assert [m.name for m in make_reader(f).iter_metadata()] == ["rosbag2"]
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["custom_data"] == {"scale": "0.7"}  # from the rosbag2 metadata record


def test_a_complete_bag_is_left_as_it_is(tmp_path):
    bag = tmp_path / "bag"
    writer = BagWriter(bag)
    topic = writer.add_topic("/joint_states", "sensor_msgs/msg/JointState", [])
    writer.write(topic, bytes(24), T0_NS, T0_NS)
    writer.close()
    file = next(bag.glob("*.mcap"))
    before = file.read_bytes(), (bag / "metadata.yaml").read_text()
    report = repair_bag(bag)
    assert report.complete and not report.metadata_rewritten
    assert (file.read_bytes(), (bag / "metadata.yaml").read_text()) == before
    (bag / "metadata.yaml").unlink()
    assert repair_bag(bag).metadata_rewritten
    assert (bag / "metadata.yaml").read_text() == before[1]


def test_a_bag_still_being_written_is_refused(tmp_path):
    writer = BagWriter(tmp_path / "bag")
    with pytest.raises(RepairError, match="locked by the recorder"):
        repair_bag(tmp_path / "bag")
    writer.close()
    assert repair_bag(tmp_path / "bag").complete


def run_repair(*args):
    return subprocess.run([sys.executable, "-m", "recorder", "repair", *map(str, args)],
                          capture_output=True, text=True, cwd=ROOT, timeout=60)


def test_the_repair_command_prints_what_it_kept_and_exits_0(tmp_path):
    bag = unfinished_copy(tmp_path, "bag")
    out = run_repair(bag)
    assert out.returncode == 0, out.stderr
    kept = kept_of(chunks_on_disk(1500))
    joint, grf = len(kept["/joint_states"]), len(kept["/grf"])
    assert out.stdout.startswith(f"repaired {bag}: source_0.mcap kept {joint + grf} messages ")
    assert f"/joint_states {joint}, /grf {grf}" in out.stdout
    again = run_repair(bag)
    assert again.returncode == 0 and "is complete" in again.stdout and "nothing changed" in again.stdout


def bad_bags(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    (tmp_path / "empty_dir").mkdir()
    (tmp_path / "empty_file").mkdir()
    (tmp_path / "empty_file" / "x_0.mcap").write_bytes(b"")
    (tmp_path / "not_mcap").mkdir()
    (tmp_path / "not_mcap" / "x_0.mcap").write_bytes(b"PK\x03\x04 a zip, not a bag")
    (tmp_path / "no_header").mkdir()
    (tmp_path / "no_header" / "x_0.mcap").write_bytes(b"\x89MCAP0\r\n\x01\x05")
    (tmp_path / "two_files").mkdir()
    for name in ("a.mcap", "b.mcap"):
        (tmp_path / "two_files" / name).write_bytes(b"\x89MCAP0\r\n")
    (tmp_path / "bad_yaml").mkdir()
    (tmp_path / "bad_yaml" / "x_0.mcap").write_bytes(b"\x89MCAP0\r\n")
    (tmp_path / "bad_yaml" / "metadata.yaml").write_bytes(b"\xff\xfe: [")
    (tmp_path / "a_file").write_text("x")
    return {"missing": (tmp_path / "nope", "no such directory"),
            "a file": (tmp_path / "a_file", "not a directory"),
            "no mcap": (tmp_path / "empty_dir", "found none"),
            "empty mcap": (tmp_path / "empty_file", "is empty"),
            "not mcap": (tmp_path / "not_mcap", "not an MCAP file"),
            "no header": (tmp_path / "no_header", "header is missing or cut"),
            "two files": (tmp_path / "two_files", "found a.mcap, b.mcap"),
            "bad metadata": (tmp_path / "bad_yaml", "metadata.yaml cannot be read")}


@pytest.mark.parametrize("case", ["missing", "a file", "no mcap", "empty mcap", "not mcap", "no header",
                                  "two files", "bad metadata"])
def test_a_bag_that_cannot_be_repaired_exits_2_with_one_line_naming_it(tmp_path, case):
    path, words = bad_bags(tmp_path)[case]
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    out = run_repair(path)
    assert out.returncode == 2 and out.stdout == ""
    assert out.stderr.count("\n") == 1 and str(path) in out.stderr and words in out.stderr, out.stderr
    assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == before  # nothing touched


def test_a_bag_directory_is_refused_unless_it_can_be_created_empty(tmp_path):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "old_0.mcap").write_bytes(b"")
    (tmp_path / "a_file").write_text("")
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    assert "is not empty" in bag_directory_problem(tmp_path / "full")
    assert "not a directory" in bag_directory_problem(tmp_path / "a_file")
    assert "a_file is not a directory" in bag_directory_problem(tmp_path / "a_file" / "deeper" / "bag")
    assert "broken symbolic link" in bag_directory_problem(tmp_path / "dangling")
    assert "not writable" in bag_directory_problem(Path("/sys/bag"))  # refused even to root
    assert bag_directory_problem(tmp_path / "empty") is None
    assert bag_directory_problem(tmp_path / "new" / "deeper" / "bag") is None
    assert not (tmp_path / "new").exists() and list((tmp_path / "empty").iterdir()) == []
    with pytest.raises(BagDirectoryError, match="is not empty"):
        BagWriter(tmp_path / "full")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a read-only directory")
def test_a_directory_without_write_permission_is_refused(tmp_path):
    (tmp_path / "ro").mkdir(mode=0o555)
    assert "not writable (Permission denied)" in bag_directory_problem(tmp_path / "ro" / "bag")
