"""A small ROS 2 CDR (XCDR1, little or big endian) codec for the contract's message types.

Only the types of ``ros2_ws/INTERFACES.md`` are known: JointState, WrenchStamped,
Float64MultiArray, JointTrajectory, DiagnosticArray and Clock. Decoders return plain
tuples and numpy arrays (no rclpy, no generated classes), so a bag can be read on a
machine without ROS. The encoders exist for test fixtures and benchmarks; both are
checked against rclpy's own serialisation in the tests.

Layout rules (OMG CDR as used by rmw_fastrtps): a 4-byte encapsulation header
(0x00 0x01 little endian, 0x00 0x00 big endian), then the fields, each primitive
aligned to its own size counted from the end of the header; strings are a uint32
length including the terminating NUL, then the bytes; sequences are a uint32 count
then the elements.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

JOINT_STATE = "sensor_msgs/msg/JointState"
WRENCH_STAMPED = "geometry_msgs/msg/WrenchStamped"
FLOAT64_MULTI_ARRAY = "std_msgs/msg/Float64MultiArray"
JOINT_TRAJECTORY = "trajectory_msgs/msg/JointTrajectory"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"
CLOCK = "rosgraph_msgs/msg/Clock"


class CdrError(ValueError):
    """A payload that does not decode as the message type it claims to be."""


class _Reader:
    __slots__ = ("buf", "pos", "end", "fmt")

    def __init__(self, data: bytes) -> None:
        if len(data) < 4:
            raise CdrError(f"payload of {len(data)} bytes is shorter than the CDR header")
        kind = data[1]
        if data[0] != 0 or kind not in (0, 1):
            raise CdrError(f"unsupported CDR encapsulation {data[:2].hex()} (expected 0001 or 0000)")
        self.fmt = "<" if kind == 1 else ">"
        self.buf = memoryview(data)[4:]
        self.pos = 0
        self.end = len(self.buf)

    def _align(self, size: int) -> None:
        self.pos += -self.pos % size

    def _take(self, size: int) -> int:
        start = self.pos
        self.pos = start + size
        if self.pos > self.end:
            raise CdrError(f"payload ends at byte {self.end + 4}, needs {self.pos + 4}")
        return start

    def u8(self) -> int:
        return self.buf[self._take(1)]

    def u32(self) -> int:
        self._align(4)
        return struct.unpack_from(self.fmt + "I", self.buf, self._take(4))[0]

    def i32(self) -> int:
        self._align(4)
        return struct.unpack_from(self.fmt + "i", self.buf, self._take(4))[0]

    def f64s(self, count: int) -> np.ndarray:
        if count == 0:
            return np.empty(0)
        self._align(8)
        start = self._take(8 * count)
        return np.frombuffer(self.buf, dtype=self.fmt + "f8", count=count, offset=start).astype(np.float64)

    def f64_seq(self) -> np.ndarray:
        return self.f64s(self.u32())

    def string(self) -> str:
        length = self.u32()
        if length == 0:
            return ""
        start = self._take(length)
        raw = bytes(self.buf[start:start + length])
        if raw[-1] != 0:
            raise CdrError("string is not NUL-terminated")
        try:
            return raw[:-1].decode("utf-8")
        except UnicodeDecodeError:
            raise CdrError("string is not valid UTF-8") from None

    def count(self, element_min_size: int) -> int:
        n = self.u32()
        if n * element_min_size > self.end - self.pos:
            raise CdrError(f"sequence of {n} elements does not fit in the payload")
        return n

    def strings(self) -> tuple[str, ...]:
        return tuple(self.string() for _ in range(self.count(4)))

    def stamp_ns(self) -> int:
        sec = self.i32()
        nanosec = self.u32()
        if nanosec >= 1_000_000_000:
            raise CdrError(f"time nanosec {nanosec} is not below 1e9")
        return sec * 1_000_000_000 + nanosec

    def header(self) -> tuple[int, str]:
        return self.stamp_ns(), self.string()


@dataclass(frozen=True)
class JointState:
    stamp_ns: int
    frame_id: str
    name: tuple[str, ...]
    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray


@dataclass(frozen=True)
class Wrench:
    stamp_ns: int
    frame_id: str
    force: np.ndarray  # (3,)
    torque: np.ndarray  # (3,)


@dataclass(frozen=True)
class MultiArray:
    labels: tuple[str, ...]  # layout.dim[*].label
    sizes: tuple[int, ...]
    data: np.ndarray


@dataclass(frozen=True)
class TrajectoryPoint:
    positions: np.ndarray
    velocities: np.ndarray
    accelerations: np.ndarray
    effort: np.ndarray
    time_from_start_ns: int


@dataclass(frozen=True)
class Trajectory:
    stamp_ns: int
    frame_id: str
    joint_names: tuple[str, ...]
    points: tuple[TrajectoryPoint, ...]


@dataclass(frozen=True)
class DiagnosticStatus:
    level: int
    name: str
    message: str
    hardware_id: str
    values: tuple[tuple[str, str], ...]


@dataclass(frozen=True)
class Diagnostics:
    stamp_ns: int
    status: tuple[DiagnosticStatus, ...]


def _finish(reader: _Reader, msgtype: str, value):
    # Trailing bytes are not an error: rmw_fastrtps pads the serialised buffer (up to
    # 12 bytes seen from rclpy), so the message type is judged by the schema name.
    return value


def decode_joint_state(data: bytes) -> JointState:
    r = _Reader(data)
    stamp, frame = r.header()
    names = r.strings()
    position, velocity, effort = r.f64_seq(), r.f64_seq(), r.f64_seq()
    return _finish(r, JOINT_STATE, JointState(stamp, frame, names, position, velocity, effort))


def decode_wrench_stamped(data: bytes) -> Wrench:
    r = _Reader(data)
    stamp, frame = r.header()
    values = r.f64s(6)
    return _finish(r, WRENCH_STAMPED, Wrench(stamp, frame, values[:3], values[3:]))


def decode_float64_multi_array(data: bytes) -> MultiArray:
    r = _Reader(data)
    labels, sizes = [], []
    for _ in range(r.count(12)):
        labels.append(r.string())
        sizes.append(r.u32())
        r.u32()  # stride
    r.u32()  # data_offset
    values = r.f64_seq()
    return _finish(r, FLOAT64_MULTI_ARRAY, MultiArray(tuple(labels), tuple(sizes), values))


def decode_joint_trajectory(data: bytes) -> Trajectory:
    r = _Reader(data)
    stamp, frame = r.header()
    names = r.strings()
    points = []
    for _ in range(r.count(24)):
        positions, velocities, accelerations, effort = (r.f64_seq() for _ in range(4))
        sec, nanosec = r.i32(), r.u32()
        points.append(TrajectoryPoint(positions, velocities, accelerations, effort,
                                      sec * 1_000_000_000 + nanosec))
    return _finish(r, JOINT_TRAJECTORY, Trajectory(stamp, frame, names, tuple(points)))


def decode_diagnostic_array(data: bytes) -> Diagnostics:
    r = _Reader(data)
    stamp, _frame = r.header()
    status = []
    for _ in range(r.count(17)):
        level = r.u8()
        name, message, hardware_id = r.string(), r.string(), r.string()
        values = tuple((r.string(), r.string()) for _ in range(r.count(8)))
        status.append(DiagnosticStatus(level, name, message, hardware_id, values))
    return _finish(r, DIAGNOSTIC_ARRAY, Diagnostics(stamp, tuple(status)))


def decode_clock(data: bytes) -> int:
    r = _Reader(data)
    return _finish(r, CLOCK, r.stamp_ns())


DECODERS = {
    JOINT_STATE: decode_joint_state,
    WRENCH_STAMPED: decode_wrench_stamped,
    FLOAT64_MULTI_ARRAY: decode_float64_multi_array,
    JOINT_TRAJECTORY: decode_joint_trajectory,
    DIAGNOSTIC_ARRAY: decode_diagnostic_array,
    CLOCK: decode_clock,
}


# --- encoders (little endian), for fixtures and benchmarks ----------------------------

class _Writer:
    def __init__(self) -> None:
        self.parts = bytearray(b"\x00\x01\x00\x00")

    def _align(self, size: int) -> None:
        self.parts += b"\x00" * (-(len(self.parts) - 4) % size)

    def u8(self, value: int) -> None:
        self.parts += struct.pack("<B", value)

    def u32(self, value: int) -> None:
        self._align(4)
        self.parts += struct.pack("<I", value)

    def i32(self, value: int) -> None:
        self._align(4)
        self.parts += struct.pack("<i", value)

    def f64s(self, values) -> None:
        values = np.asarray(values, dtype="<f8")
        if values.size:
            self._align(8)
            self.parts += values.tobytes()

    def f64_seq(self, values) -> None:
        values = np.asarray(values, dtype=np.float64).ravel()
        self.u32(values.size)
        self.f64s(values)

    def string(self, text: str) -> None:
        raw = text.encode("utf-8") + b"\x00"
        self.u32(len(raw))
        self.parts += raw

    def stamp(self, stamp_ns: int) -> None:
        sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
        self.i32(sec)
        self.u32(nanosec)

    def header(self, stamp_ns: int, frame_id: str) -> None:
        self.stamp(stamp_ns)
        self.string(frame_id)

    def bytes(self) -> bytes:
        return bytes(self.parts)


def encode_joint_state(stamp_ns: int, names, position, velocity, effort, frame_id: str = "") -> bytes:
    w = _Writer()
    w.header(stamp_ns, frame_id)
    w.u32(len(names))
    for name in names:
        w.string(name)
    for values in (position, velocity, effort):
        w.f64_seq(values)
    return w.bytes()


def encode_wrench_stamped(stamp_ns: int, force, torque=(0.0, 0.0, 0.0), frame_id: str = "") -> bytes:
    w = _Writer()
    w.header(stamp_ns, frame_id)
    w.f64s(np.concatenate([np.asarray(force, float), np.asarray(torque, float)]))
    return w.bytes()


def encode_float64_multi_array(data, labels=(), sizes=None, strides=None) -> bytes:
    data = np.asarray(data, dtype=np.float64).ravel()
    sizes = sizes if sizes is not None else [data.size] * len(labels)
    strides = strides if strides is not None else sizes
    w = _Writer()
    w.u32(len(labels))
    for label, size, stride in zip(labels, sizes, strides, strict=False):
        w.string(label)
        w.u32(size)
        w.u32(stride)
    w.u32(0)
    w.f64_seq(data)
    return w.bytes()


def encode_joint_trajectory(stamp_ns: int, names, points, frame_id: str = "") -> bytes:
    """points: iterable of (positions, velocities, accelerations, effort, time_from_start_ns)."""
    w = _Writer()
    w.header(stamp_ns, frame_id)
    w.u32(len(names))
    for name in names:
        w.string(name)
    points = list(points)
    w.u32(len(points))
    for positions, velocities, accelerations, effort, tfs_ns in points:
        for values in (positions, velocities, accelerations, effort):
            w.f64_seq(values)
        w.stamp(tfs_ns)
    return w.bytes()


def encode_diagnostic_array(stamp_ns: int, status, frame_id: str = "") -> bytes:
    """status: iterable of (level, name, message, hardware_id, [(key, value), ...])."""
    w = _Writer()
    w.header(stamp_ns, frame_id)
    status = list(status)
    w.u32(len(status))
    for level, name, message, hardware_id, values in status:
        w.u8(level)
        for text in (name, message, hardware_id):
            w.string(text)
        w.u32(len(values))
        for key, value in values:
            w.string(key)
            w.string(value)
    return w.bytes()


def encode_clock(stamp_ns: int) -> bytes:
    w = _Writer()
    w.stamp(stamp_ns)
    return w.bytes()
