"""stack_contract.cdr against rclpy's own serializer, both ways, for any content a sender
may put in the contract's messages; and every truncated or garbled message is a CdrError,
never a wrong value. The conversions' ``*_from_cdr`` readers agree with ``*_from_msg``."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from geometry_msgs.msg import WrenchStamped
from hypothesis import given, settings
from hypothesis import strategies as st
from rclpy.serialization import deserialize_message, serialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from stack_common import conversions as conv
from stack_contract import cdr, samples

# ROS strings are C strings of UTF-8: no NUL, no lone surrogates
texts = st.text(st.characters(blacklist_characters="\x00", blacklist_categories=("Cs",)), max_size=12)
names = st.lists(texts, max_size=5)
floats = st.floats(allow_nan=True, allow_infinity=True)
float_lists = st.lists(floats, max_size=6)
stamps = st.tuples(st.integers(-2**31, 2**31 - 1), st.integers(0, 999_999_999))


def same_floats(a, b) -> bool:
    return len(a) == len(b) and all(x == y or (math.isnan(x) and math.isnan(y))
                                    for x, y in zip(a, b, strict=True))


def joint_state(stamp, frame, name, position, velocity, effort) -> JointState:
    msg = JointState(name=name, position=position, velocity=velocity, effort=effort)
    msg.header.stamp.sec, msg.header.stamp.nanosec = stamp
    msg.header.frame_id = frame
    return msg


@settings(max_examples=200, deadline=None)
@given(stamps, texts, names, float_lists, float_lists, float_lists)
def test_joint_state_reads_what_rclpy_writes_and_back(stamp, frame, name, position, velocity, effort):
    msg = joint_state(stamp, frame, name, position, velocity, effort)
    fields = cdr.read_joint_state(serialize_message(msg))
    assert fields.stamp_ns == stamp[0] * 1_000_000_000 + stamp[1]
    assert (fields.frame_id, list(fields.name)) == (frame, name)
    for mine, theirs in ((fields.position, position), (fields.velocity, velocity), (fields.effort, effort)):
        assert same_floats(mine, theirs)
    back = deserialize_message(cdr.joint_state_writer(fields.stamp_ns, name, position, velocity, effort,
                                                      frame).bytes(), JointState)
    assert (back.header.stamp.sec, back.header.stamp.nanosec) == stamp
    assert back.header.frame_id == frame and list(back.name) == name
    assert same_floats(back.position, position) and same_floats(back.effort, effort)


@settings(max_examples=100, deadline=None)
@given(stamps, texts, st.lists(floats, min_size=6, max_size=6))
def test_wrench_stamped_both_ways(stamp, frame, values):
    msg = WrenchStamped()
    msg.header.stamp.sec, msg.header.stamp.nanosec = stamp
    msg.header.frame_id = frame
    f, t = msg.wrench.force, msg.wrench.torque
    f.x, f.y, f.z, t.x, t.y, t.z = values
    fields = cdr.read_wrench_stamped(serialize_message(msg))
    assert fields.frame_id == frame and same_floats((*fields.force, *fields.torque), values)
    written = cdr.wrench_stamped_writer(fields.stamp_ns, frame, values[:3], values[3:]).bytes()
    back = deserialize_message(written, WrenchStamped)
    bf, bt = back.wrench.force, back.wrench.torque
    assert back.header == msg.header and same_floats((bf.x, bf.y, bf.z, bt.x, bt.y, bt.z), values)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(texts, st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1)),
                max_size=3), st.integers(0, 2**32 - 1), float_lists)
def test_float64_multi_array_reads_what_rclpy_writes(dims, offset, data):
    msg = Float64MultiArray(data=data)
    msg.layout.dim = [MultiArrayDimension(label=label, size=size, stride=stride)
                      for label, size, stride in dims]
    msg.layout.data_offset = offset
    fields = cdr.read_float64_multi_array(serialize_message(msg))
    assert [tuple(d) for d in fields.dim] == dims and fields.data_offset == offset
    assert same_floats(fields.data, data)


@settings(max_examples=100, deadline=None)
@given(texts, st.lists(st.floats(allow_nan=False), max_size=30))
def test_float64_multi_array_writes_what_rclpy_reads(label, data):
    back = deserialize_message(cdr.float64_multi_array_writer(label, data).bytes(),
                               Float64MultiArray)
    assert [(d.label, d.size, d.stride) for d in back.layout.dim] == [(label, len(data), len(data))]
    assert back.layout.data_offset == 0 and list(back.data) == data


@settings(max_examples=100, deadline=None)
@given(stamps, names, st.lists(st.tuples(float_lists, float_lists, float_lists, float_lists, stamps),
                               max_size=3))
def test_joint_trajectory_reads_what_rclpy_writes(stamp, joint_names, points):
    msg = JointTrajectory(joint_names=joint_names)
    msg.header.stamp.sec, msg.header.stamp.nanosec = stamp
    for positions, velocities, accelerations, effort, t in points:
        point = JointTrajectoryPoint(positions=positions, velocities=velocities,
                                     accelerations=accelerations, effort=effort)
        point.time_from_start.sec, point.time_from_start.nanosec = t
        msg.points.append(point)
    fields = cdr.read_joint_trajectory(serialize_message(msg))
    assert list(fields.joint_names) == joint_names and len(fields.points) == len(points)
    for mine, (positions, velocities, accelerations, effort, t) in zip(fields.points, points, strict=True):
        assert same_floats(mine.positions, positions) and same_floats(mine.velocities, velocities)
        assert same_floats(mine.accelerations, accelerations) and same_floats(mine.effort, effort)
        assert mine.time_from_start_ns == t[0] * 1_000_000_000 + t[1]


def test_one_point_trajectory_and_clock_write_what_rclpy_reads():
    data = cdr.joint_trajectory_point_writer(1_500_000_000, ["a", "b"], [1.0, 2.0], [3.0, 4.0],
                                             [5.0, 6.0]).bytes()
    msg = deserialize_message(data, JointTrajectory)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1, 500_000_000)
    assert list(msg.joint_names) == ["a", "b"] and len(msg.points) == 1
    assert list(msg.points[0].accelerations) == [5.0, 6.0] and list(msg.points[0].effort) == []
    clock = deserialize_message(cdr.write_clock(3_000_000_007), Clock)
    assert (clock.clock.sec, clock.clock.nanosec) == (3, 7)
    assert cdr.read_clock(serialize_message(clock)) == 3_000_000_007


def test_big_endian_messages_are_read():
    frame = b"treadmill\x00"
    body = struct.pack(">iII", 2, 5, len(frame)) + frame + bytes(-len(frame) % 4)
    body += bytes(-len(body) % 8) + struct.pack(">6d", -1.0, 0.0, 2.0, 0.0, 0.0, 0.0)
    fields = cdr.read_wrench_stamped(b"\x00\x00\x00\x00" + body)
    assert fields.stamp_ns == 2_000_000_005 and fields.frame_id == "treadmill"
    assert fields.force == (-1.0, 0.0, 2.0)


def test_every_truncation_and_bad_header_is_a_cdr_error():
    data = cdr.joint_state_writer(7, ("hip_vertical", "thigh", "knee"), [1.0, 2.0, 3.0], [4.0, 5.0, 6.0],
                                  [7.0, 8.0, 9.0]).bytes()
    for end in range(len(data)):
        with pytest.raises(cdr.CdrError):
            cdr.read_joint_state(data[:end])
    for header in (b"\x00\x07\x00\x00", b"\x01\x01\x00\x00"):
        with pytest.raises(cdr.CdrError, match="encapsulation"):
            cdr.read_joint_state(header + data[4:])
    huge_count = bytearray(data)
    huge_count[20:24] = struct.pack("<I", 2**32 - 1)  # the name count
    with pytest.raises(cdr.CdrError, match="ends inside"):
        cdr.read_joint_state(bytes(huge_count))
    with pytest.raises(cdr.CdrError, match="UTF-8"):
        cdr.read_joint_state(data[:28] + b"\xff" + data[29:])


# --- the conversions' two entry points agree ---------------------------------------------------

def test_cdr_writers_equal_the_message_writers():
    state, effort = np.arange(6) / 7.0, np.array([1.0, -2.0, 3.0])
    pairs = [(conv.joint_state_cdr(12, 1000.0, state, effort),
              conv.joint_state_msg(12, 1000.0, state, effort)),
             (conv.grf_cdr(12, 1000.0, 10.0, 50.0), conv.grf_msg(12, 1000.0, 10.0, 50.0)),
             (conv.command_cdr(effort), conv.command_msg(effort)),
             (conv.reference_cdr(12, 1000.0, np.arange(9.0)), conv.reference_msg(12, 1000.0, np.arange(9.0))),
             (conv.clock_cdr(12, 1000.0), conv.clock_msg(12, 1000.0)),
             (conv.controller_state_cdr(0.012, np.arange(20.0), effort, -effort),
              conv.controller_state_msg(0.012, np.arange(20.0), effort, -effort))]
    for data, msg in pairs:
        assert deserialize_message(data, type(msg)) == msg


@pytest.mark.parametrize("changes", [
    {}, {"name": ["knee", "hip_vertical", "thigh"]}, {"position": [0.0, math.nan, 0.1]},
    {"velocity": [0.0, 1.0]}, {"effort": []}, {"name": ["hip_vertical", "thigh", "ankle"]},
    {"name": ["thigh", "thigh", "knee"]},
])
def test_joint_state_from_cdr_equals_from_msg(changes):
    msg = conv.joint_state_msg(5, 1000.0, np.arange(6.0), np.ones(3))
    for name, value in changes.items():
        setattr(msg, name, value)
    outcomes = []
    for read in (lambda: conv.joint_state_from_msg(msg, 1000.0),
                 lambda: conv.joint_state_from_cdr(serialize_message(msg), 1000.0)):
        try:
            s = read()
            effort = None if s.effort is None else s.effort.tolist()
            outcomes.append((s.k, s.q.tolist(), s.dq.tolist(), effort))
        except conv.MessageRejected as exc:
            outcomes.append(exc.reason)
    assert outcomes[0] == outcomes[1]


def test_malformed_bytes_are_rejected_with_their_own_reason():
    for read in (lambda d: conv.joint_state_from_cdr(d, 1000.0), lambda d: conv.grf_from_cdr(d, 1000.0),
                 conv.command_from_cdr, lambda d: conv.reference_from_cdr(d, 1000.0)):
        with pytest.raises(conv.MessageRejected) as exc:
            read(b"\x00\x01\x00\x00\x05")
        assert exc.value.reason == conv.MALFORMED


# --- the contract's fixed shapes: template path == general path --------------------------------

LAYOUTS = {  # name: (layout, rclpy message writer, general cdr reader -> (stamp or None, values))
    "joint_state": (samples.JOINT_STATE_LAYOUT,
                    lambda v: conv.joint_state_msg(7, 1000.0, v[:6], v[6:9]),
                    lambda d: (lambda m: (m.stamp_ns, [*m.position, *m.velocity, *m.effort]))(
                        cdr.read_joint_state(d))),
    "grf": (samples.GRF_LAYOUT, lambda v: _wrench(v),
            lambda d: (lambda m: (m.stamp_ns, [*m.force, *m.torque]))(cdr.read_wrench_stamped(d))),
    "reference": (samples.REFERENCE_LAYOUT, lambda v: conv.reference_msg(7, 1000.0, v[:9]),
                  lambda d: (lambda m: (m.stamp_ns, [*m.points[0].positions, *m.points[0].velocities,
                                                     *m.points[0].accelerations]))(cdr.read_joint_trajectory(d))),
    "command": (samples.COMMAND_LAYOUT, lambda v: conv.command_msg(v[:3]),
                lambda d: (None, list(cdr.read_float64_multi_array(d).data))),
}


def _wrench(v):
    msg = conv.grf_msg(7, 1000.0, 0.0, 0.0)
    f, t = msg.wrench.force, msg.wrench.torque
    f.x, f.y, f.z, t.x, t.y, t.z = v[:6]
    return msg


@pytest.mark.parametrize("name", LAYOUTS)
@settings(max_examples=50, deadline=None)
@given(values=st.lists(st.floats(allow_nan=False), min_size=9, max_size=9))
def test_fixed_layouts_read_rclpy_bytes_and_write_what_rclpy_reads(name, values):
    layout, make_msg, read_general = LAYOUTS[name]
    msg = make_msg(np.array(values))
    data = serialize_message(msg)  # rclpy leaves its padding bytes uninitialised
    assert layout.read(data) == read_general(data)
    stamp, fields = read_general(data)
    written = layout.write(stamp, fields)
    assert deserialize_message(written, type(msg)) == msg
    assert read_general(written) == (stamp, fields)


@pytest.mark.parametrize("name", LAYOUTS)
def test_any_changed_byte_outside_stamp_values_and_padding_leaves_the_template_path(name):
    layout, make_msg, read_general = LAYOUTS[name]
    data = layout.write(7_000_000, [1.0] * layout.n_values)
    variable = set(range(4, 12)) if name != "command" else set()
    for offset, count in ((o, b.size // 8) for o, b in layout._blocks):
        variable |= set(range(offset, offset + 8 * count))
    for begin, end, _ in layout._constant:
        assert not variable & set(range(begin, end))
    for i in (i for begin, end, _ in layout._constant for i in range(begin, end)):
        changed = bytearray(data)
        changed[i] ^= 0x01
        assert layout.read(bytes(changed)) is None, i
    assert layout.read(data[:-1]) is None  # shorter than the shape
    with pytest.raises(ValueError, match="values"):
        layout.write(7_000_000, [1.0] * (layout.n_values + 1))


# --- what no conforming writer sends ------------------------------------------------------------

def _joint_state_bytes(stamp_ns=7, names=("hip_vertical", "thigh", "knee"), frame=""):
    return cdr.joint_state_writer(stamp_ns, names, [1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0],
                                  frame).bytes()


@pytest.mark.parametrize("payload, match", [
    (b"\x00\x01", "encapsulation"),
    (b"\x01\x00\x00\x00" + bytes(40), "encapsulation"),
    (_joint_state_bytes()[:-9], "ends inside"),
    (b"\x00\x01\x00\x00" + bytes(8) + b"\x01\x00\x00\x00" + bytes(4) + b"\xff\xff\xff\x7f", "ends inside"),
    (b"\x00\x01\x00\x00" + bytes(4) + b"\xff\xff\xff\x7f", "nanosec"),  # nanosec ≥ 1e9
    (b"\x00\x01\x00\x00" + bytes(4) + struct.pack("<I", 1_000_000_000) + bytes(40), "nanosec"),
])
def test_reader_refuses_bad_payloads(payload, match):
    with pytest.raises(cdr.CdrError, match=match):
        cdr.read_joint_state(payload)


def test_a_string_without_its_nul_is_refused():
    data = bytearray(_joint_state_bytes(frame="abc"))
    assert data[16:20] == b"abc\x00"
    data[19] = ord("d")
    with pytest.raises(cdr.CdrError, match="NUL"):
        cdr.read_joint_state(bytes(data))


def test_a_message_of_another_type_is_refused():
    with pytest.raises(cdr.CdrError):  # a Clock is too short for a JointState's sequences
        cdr.read_joint_state(cdr.write_clock(5))


@settings(max_examples=50, deadline=None)
@given(stamps, st.lists(st.tuples(st.integers(0, 3), texts, texts, texts, st.lists(st.tuples(texts, texts),
                                                                                     max_size=3)),
                        max_size=3))
def test_diagnostic_array_both_ways(stamp, status):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    msg = DiagnosticArray(status=[DiagnosticStatus(level=bytes([level]), name=name, message=message,
                                                   hardware_id=hw, values=[KeyValue(key=k, value=v)
                                                                           for k, v in values])
                                  for level, name, message, hw, values in status])
    msg.header.stamp.sec, msg.header.stamp.nanosec = stamp
    fields = cdr.read_diagnostic_array(serialize_message(msg))
    assert fields.stamp_ns == stamp[0] * 1_000_000_000 + stamp[1]
    assert [tuple(s[:4]) + (list(s.values),) for s in fields.status] == \
        [(level, name, message, hw, values) for level, name, message, hw, values in status]
    written = cdr.diagnostic_array_writer(fields.stamp_ns, status).bytes()
    assert deserialize_message(written, DiagnosticArray) == msg


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 3), st.lists(texts, max_size=6))
def test_a_run_of_strings_is_written_and_padded_as_one_string_at_a_time(offset, values):
    """string_run's bookkeeping against the layout rule written out: each string's length
    aligned to 4 from the header's end, its bytes and NUL, the gaps recorded (or not)."""
    expected, gaps = bytearray(cdr.LITTLE_ENDIAN_HEADER + bytes(offset)), []
    for value in values:
        gap = -(len(expected) - 4) % 4
        if gap:
            gaps.append((len(expected), len(expected) + gap))
            expected += bytes(gap)
        encoded = value.encode("utf-8")
        expected += (len(encoded) + 1).to_bytes(4, "little") + encoded + b"\x00"
    recorded, unrecorded = cdr.CdrWriter(), cdr.CdrWriter(record_padding=False)
    for writer in (recorded, unrecorded):
        for _ in range(offset):
            writer.uint8(0)
    assert recorded.string_run(values).bytes() == bytes(expected) == unrecorded.string_run(values).bytes()
    assert recorded.padding == gaps and unrecorded.padding is None


def test_a_nodes_diagnostics_bytes_are_the_message_rclpy_reads():
    from diagnostic_msgs.msg import DiagnosticArray

    from stack_common.diagnostics import WARN, diagnostic_cdr

    data = diagnostic_cdr(1_500_000_001, "sim_node", WARN, "running", {"steps": 12, "final": "false", 3: 0.5})
    msg = deserialize_message(data, DiagnosticArray)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1, 500_000_001)
    [status] = msg.status
    assert (status.level, status.name, status.message, status.hardware_id) == (bytes([WARN]), "sim_node",
                                                                               "running", "")
    assert [(kv.key, kv.value) for kv in status.values] == [("steps", "12"), ("final", "false"), ("3", "0.5")]


# --- the batch reader reads as the one-message reader -------------------------------------------

ALL_LAYOUTS = {name: v for name, v in vars(samples).items() if isinstance(v, cdr.FixedLayout)}


@pytest.mark.parametrize("name", sorted(ALL_LAYOUTS))
@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_read_many_equals_read_for_every_message(name, data):
    """Valid messages, messages with a byte flipped anywhere (stamp and padding included), cut
    and padded ones, concatenated in one buffer: read_many says what read says, message by message."""
    layout = ALL_LAYOUTS[name]
    payloads = []
    for _ in range(data.draw(st.integers(1, 8))):
        values = data.draw(st.lists(st.floats(), min_size=layout.n_values, max_size=layout.n_values))
        payload = bytearray(layout.write(data.draw(st.integers(-2**31 * 10**9, 2**31 * 10**9 - 1)), values))
        change = data.draw(st.sampled_from(["none", "flip", "cut", "pad"]))
        if change == "flip":
            payload[data.draw(st.integers(0, len(payload) - 1))] ^= 1 << data.draw(st.integers(0, 7))
        elif change == "cut":
            payload = payload[:data.draw(st.integers(0, len(payload) - 1))]
        elif change == "pad":
            payload += bytes(data.draw(st.integers(1, 12)))
        payloads.append(bytes(payload))
    buffer = np.frombuffer(b"\xaa" * 3 + b"".join(payloads), dtype=np.uint8)
    lengths = np.array([len(p) for p in payloads], dtype=np.int64)
    offsets = 3 + np.concatenate([[0], np.cumsum(lengths)[:-1]])
    ok, stamps, values = layout.read_many(buffer, offsets, lengths)
    for i, payload in enumerate(payloads):
        one = layout.read(payload)
        assert ok[i] == (one is not None)
        if one is not None:
            assert (stamps[i] if layout._stamped else None) == one[0]
            assert same_floats(values[i].tolist(), one[1])
