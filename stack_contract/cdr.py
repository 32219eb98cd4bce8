"""CDR (OMG XCDR1, as rmw_fastrtps writes it) for the contract's messages: the one codec.

Parsing a message with rclpy costs a C-to-Python conversion and a Python object per
field; on the lockstep critical path (state and GRF out, command back, at 1 kHz) that
was a fifth of the controller's time (py-spy, docs/ros_stack.md). The nodes therefore
take and publish these topics as serialized bytes and use this module, which reads and
writes exactly the wire format, for any content a sender may put in the message
(names in any order, any lengths, a stamped frame, several trajectory points). The
offline analysis reads bags with the same code; :meth:`FixedLayout.read_many` reads a
whole batch of one message shape in a compiled loop.

Layout rules (checked against ``rclpy.serialization`` in tests/test_cdr.py): a 4-byte
encapsulation header (``00 01`` little endian, ``00 00`` big endian, two option bytes),
then the fields in order, each aligned to its own size counted from the end of the
header; a string is a uint32 length including the NUL, the bytes and the NUL; a
sequence is a uint32 count and the elements (no alignment when it is empty). Padding is
written as zeros; trailing bytes after the last field are ignored when reading
(rmw_fastrtps pads its buffers). Reading refuses what no conforming writer produces: a
string whose last byte is not its NUL, a time stamp with nanosec ≥ 10⁹.

No rclpy here: the codec is plain Python (and numba for the batch reader) and is tested
against rclpy's own serializer.
"""

from __future__ import annotations

import struct
from typing import NamedTuple

import numpy as np
from numba import njit

LITTLE_ENDIAN_HEADER = b"\x00\x01\x00\x00"
_ENCAPSULATION = {b"\x00\x01": "<", b"\x00\x00": ">"}  # CDR_LE, CDR_BE
_STAMP_LE = struct.Struct("<iI")  # builtin_interfaces/Time: int32 sec, uint32 nanosec
NS_PER_S = 1_000_000_000


class CdrError(ValueError):
    """Bytes that are not a well-formed CDR message of the expected type."""


# --- reading ---------------------------------------------------------------------------

class CdrReader:
    """Reads fields in order from one serialized message."""

    def __init__(self, data: bytes) -> None:
        order = _ENCAPSULATION.get(bytes(data[:2]))
        if order is None or len(data) < 4:
            raise CdrError(f"unsupported CDR encapsulation {bytes(data[:4]).hex(' ')!r} "
                           "(expected plain CDR, little or big endian)")
        self._data = data
        self._pos = 4
        self._order = order
        self._uint32 = struct.Struct(order + "I")
        self._stamp = struct.Struct(order + "iI")

    def _align(self, size: int) -> None:
        self._pos += -(self._pos - 4) % size

    def require(self, n_bytes: int, what: str) -> None:
        if self._pos + n_bytes > len(self._data):
            raise CdrError(f"message ends inside {what} (needs {n_bytes} bytes at offset "
                           f"{self._pos}, has {len(self._data) - self._pos})")

    def _unpack(self, fields: struct.Struct, what: str) -> tuple:
        """Fields of 4-byte alignment (a uint32, a time stamp)."""
        self._align(4)
        self.require(fields.size, what)
        values = fields.unpack_from(self._data, self._pos)
        self._pos += fields.size
        return values

    def uint32(self, what: str = "a count") -> int:
        return self._unpack(self._uint32, what)[0]

    def uint8(self, what: str = "a byte") -> int:
        self.require(1, what)
        self._pos += 1
        return self._data[self._pos - 1]

    def stamp_ns(self, what: str = "a time stamp") -> int:
        """builtin_interfaces/Time (int32 sec, uint32 nanosec) as integer nanoseconds."""
        sec, nanosec = self._unpack(self._stamp, what)
        if nanosec >= NS_PER_S:
            raise CdrError(f"{what} has nanosec {nanosec}, not below 10^9")
        return sec * NS_PER_S + nanosec

    def string(self, what: str = "a string") -> str:
        length = self.uint32(what)
        if length == 0:  # some writers send an empty string without its NUL
            return ""
        self.require(length, what)
        if self._data[self._pos + length - 1] != 0:
            raise CdrError(f"{what} does not end in its NUL (length {length})")
        raw = bytes(self._data[self._pos:self._pos + length - 1])
        self._pos += length
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise CdrError(f"{what} is not UTF-8: {exc}") from None

    def strings(self, what: str = "a string sequence") -> tuple[str, ...]:
        count = self.uint32(what)
        self.require(4 * count, what)  # every string takes at least its length field
        return tuple(self.string(what) for _ in range(count))

    def float64s(self, count: int, what: str = "float64 values") -> tuple[float, ...]:
        if count == 0:
            return ()
        self._align(8)
        self.require(8 * count, what)
        values = struct.unpack_from(f"{self._order}{count}d", self._data, self._pos)
        self._pos += 8 * count
        return values

    def float64_sequence(self, what: str = "a float64 sequence") -> tuple[float, ...]:
        return self.float64s(self.uint32(what), what)


# --- writing ---------------------------------------------------------------------------

class CdrWriter:
    """Appends fields in order; ``bytes()`` is the serialized message (little endian)."""

    _UINT32 = struct.Struct("<I")

    def __init__(self, record_padding: bool = True) -> None:
        self._buf = bytearray(LITTLE_ENDIAN_HEADER)
        self.float64_blocks: list[tuple[int, int]] = []  # (offset, count) of each float64s()
        # [begin, end) of each alignment gap (a FixedLayout's template needs them); None: not
        # recorded (a message written to be sent, not to be a template)
        self.padding: list[tuple[int, int]] | None = [] if record_padding else None

    def _align(self, size: int) -> None:
        n = -(len(self._buf) - 4) % size
        if n:
            if self.padding is not None:
                self.padding.append((len(self._buf), len(self._buf) + n))
            self._buf += bytes(n)

    def uint32(self, value: int) -> CdrWriter:
        self._align(4)
        self._buf += self._UINT32.pack(value)
        return self

    def uint8(self, value: int) -> CdrWriter:
        self._buf.append(value)
        return self

    def stamp_ns(self, ns: int) -> CdrWriter:
        self._align(4)
        self._buf += _STAMP_LE.pack(ns // NS_PER_S, ns % NS_PER_S)
        return self

    def string(self, value: str) -> CdrWriter:
        return self.string_run((value,))

    def strings(self, values) -> CdrWriter:
        self.uint32(len(values))
        return self.string_run(values)

    _NUL_AND_GAP = tuple(bytes(1 + gap) for gap in range(4))  # a string's NUL and the padding after it

    def string_run(self, values) -> CdrWriter:
        """:meth:`string` for each of ``values`` in turn, in one go: a diagnostics report's
        160 keys and values in ~45 µs without the padding's record, ~70 with it, against
        ~180 µs a string at a time."""
        parts, pack, nul_and_gap = [], self._UINT32.pack, self._NUL_AND_GAP
        append = parts.append
        for value in values:  # each string: its length, its bytes, its NUL and the gap after it
            encoded = value.encode("utf-8")
            n = len(encoded) + 1
            append(pack(n))
            append(encoded)
            append(nul_and_gap[-n % 4])
        if not parts:
            return self
        parts[-1] = b"\x00"  # no gap after the last string: only a next uint32 (or wider) aligns
        self._align(4)
        if self.padding is not None:
            pos = len(self._buf)
            for i in range(0, len(parts) - 3, 3):  # the gaps, read off the parts
                pos += 4 + len(parts[i + 1]) + 1
                gap = len(parts[i + 2]) - 1
                if gap:
                    self.padding.append((pos, pos + gap))
                    pos += gap
        self._buf += b"".join(parts)
        return self

    def float64s(self, values) -> CdrWriter:
        if len(values):
            self._align(8)
            self.float64_blocks.append((len(self._buf), len(values)))
            self._buf += struct.pack(f"<{len(values)}d", *values)
        return self

    def float64_sequence(self, values) -> CdrWriter:
        self.uint32(len(values))
        return self.float64s(values)

    def bytes(self) -> bytes:
        return bytes(self._buf)


# --- messages whose layout is known in advance --------------------------------------------

class FixedLayout:
    """The wire form of one message shape in which only the header stamp (if any) and the
    float64 values change from message to message: the contract's own messages, with the
    joint names, frame and lengths it fixes. Reading checks every other byte but the
    padding (which other writers leave uninitialised) against the template and unpacks
    the values at their known offsets, instead of a parse per field; a message of any
    other shape (or with a stamp no conforming writer sends) returns None and goes
    through the general reader. Writing fills a copy of the template.

    ``template``: a writer that wrote one such message (any values); ``stamped``: the
    message starts with a std_msgs/Header (the stamp at offset 4).
    """

    def __init__(self, template: CdrWriter, stamped: bool) -> None:
        self._template = template.bytes()
        self._stamped = stamped
        self._blocks = [(offset, struct.Struct(f"<{count}d")) for offset, count in template.float64_blocks]
        self.n_values = sum(count for _, count in template.float64_blocks)
        self.size = len(self._template)
        variable = sorted([(offset, offset + 8 * count) for offset, count in template.float64_blocks]
                          + template.padding + ([(4, 12)] if stamped else []))
        start = 4  # after the encapsulation header (checked on its own)
        self._constant = []
        for begin, end in [*variable, (len(self._template), len(self._template))]:
            if begin > start:
                self._constant.append((start, begin, self._template[start:begin]))
            start = max(start, end)
        # The same description as arrays, for read_many's compiled loop.
        self._template_array = np.frombuffer(self._template, dtype=np.uint8)
        self._constant_ranges = np.array([(0, 4)] + [(b, e) for b, e, _ in self._constant], dtype=np.int64)
        self._value_offsets = np.array([offset + 8 * i for offset, block in self._blocks
                                        for i in range(block.size // 8)], dtype=np.int64)

    def read(self, data: bytes):
        """(stamp_ns or None, values) if ``data`` has exactly this shape, else None."""
        if len(data) < len(self._template) or data[:4] != self._template[:4]:
            return None
        for begin, end, expected in self._constant:
            if data[begin:end] != expected:
                return None
        values = [v for offset, block in self._blocks for v in block.unpack_from(data, offset)]
        if not self._stamped:
            return None, values
        sec, nanosec = _STAMP_LE.unpack_from(data, 4)
        if nanosec >= NS_PER_S:
            return None
        return sec * NS_PER_S + nanosec, values

    def read_many(self, buffer: np.ndarray, offsets: np.ndarray, lengths: np.ndarray):
        """:meth:`read` for many messages at once: message i is ``buffer[offsets[i]:
        offsets[i] + lengths[i]]`` (``buffer`` a uint8 array, e.g. a decompressed bag
        chunk). Returns (ok, stamps_ns, values): ok[i] where :meth:`read` would return
        values, stamps (int64, 0 when unstamped) and values (n, n_values) valid there."""
        n = len(offsets)
        ok = np.empty(n, dtype=np.bool_)
        stamps = np.zeros(n, dtype=np.int64)
        bits = np.zeros((n, self.n_values), dtype=np.uint64)
        _read_fixed(buffer, np.asarray(offsets, dtype=np.int64), np.asarray(lengths, dtype=np.int64),
                    self._template_array, self._constant_ranges, self._value_offsets, self._stamped,
                    ok, stamps, bits)
        return ok, stamps, bits.view(np.float64)

    def write(self, stamp_ns: int | None, values) -> bytes:
        """The message with this stamp (ignored if unstamped) and ``n_values`` floats."""
        if len(values) != self.n_values:
            raise ValueError(f"this message holds {self.n_values} values, got {len(values)}")
        buf = bytearray(self._template)
        if self._stamped:
            _STAMP_LE.pack_into(buf, 4, stamp_ns // NS_PER_S, stamp_ns % NS_PER_S)
        i = 0
        for offset, block in self._blocks:
            n = block.size // 8
            block.pack_into(buf, offset, *values[i:i + n])
            i += n
        return bytes(buf)


@njit(cache=True, nogil=True)
def _read_fixed(buffer, offsets, lengths, template, constant_ranges, value_offsets, stamped,
                ok, stamps, bits):  # pragma: no cover (compiled; tested through read_many)
    size = template.size
    for i in range(offsets.size):
        start = offsets[i]
        if lengths[i] < size:
            ok[i] = False
            continue
        # The OR of every constant byte's XOR, without a branch (the loop vectorises: 3x
        # faster than stopping at the first difference, measured on /controller/state).
        differ = 0
        for r in range(constant_ranges.shape[0]):
            begin, end = constant_ranges[r, 0], constant_ranges[r, 1]
            got, want = buffer[start + begin:start + end], template[begin:end]
            for j in range(got.size):
                differ |= got[j] ^ want[j]
        good = differ == 0
        if good and stamped:
            sec = np.int64(0)
            nanosec = np.int64(0)
            for b in range(4):
                sec |= np.int64(buffer[start + 4 + b]) << (8 * b)
                nanosec |= np.int64(buffer[start + 8 + b]) << (8 * b)
            if sec >= 2**31:
                sec -= 2**32
            if nanosec >= 1_000_000_000:
                good = False
            else:
                stamps[i] = sec * 1_000_000_000 + nanosec
        ok[i] = good
        if good:
            for v in range(value_offsets.size):  # each float64's bits, little endian
                at = start + value_offsets[v]
                word = np.uint64(0)
                for b in range(8):
                    word |= np.uint64(buffer[at + b]) << np.uint64(8 * b)
                bits[i, v] = word


# --- the contract's messages -------------------------------------------------------------

class JointStateFields(NamedTuple):
    """sensor_msgs/JointState."""

    stamp_ns: int
    frame_id: str
    name: tuple[str, ...]
    position: tuple[float, ...]
    velocity: tuple[float, ...]
    effort: tuple[float, ...]


def read_joint_state(data: bytes) -> JointStateFields:
    r = CdrReader(data)
    stamp, frame = r.stamp_ns("header.stamp"), r.string("header.frame_id")
    return JointStateFields(stamp, frame, r.strings("name"), r.float64_sequence("position"),
                            r.float64_sequence("velocity"), r.float64_sequence("effort"))


def joint_state_writer(stamp_ns: int, names, position, velocity, effort, frame_id: str = "") -> CdrWriter:
    return (CdrWriter().stamp_ns(stamp_ns).string(frame_id).strings(names)
            .float64_sequence(position).float64_sequence(velocity).float64_sequence(effort))


class WrenchStampedFields(NamedTuple):
    """geometry_msgs/WrenchStamped."""

    stamp_ns: int
    frame_id: str
    force: tuple[float, float, float]
    torque: tuple[float, float, float]


def read_wrench_stamped(data: bytes) -> WrenchStampedFields:
    r = CdrReader(data)
    stamp, frame = r.stamp_ns("header.stamp"), r.string("header.frame_id")
    values = r.float64s(6, "wrench")
    return WrenchStampedFields(stamp, frame, values[0:3], values[3:6])


def wrench_stamped_writer(stamp_ns: int, frame_id: str, force, torque) -> CdrWriter:
    return CdrWriter().stamp_ns(stamp_ns).string(frame_id).float64s((*force, *torque))


class Dimension(NamedTuple):
    """std_msgs/MultiArrayDimension."""

    label: str
    size: int
    stride: int


class Float64MultiArrayFields(NamedTuple):
    """std_msgs/Float64MultiArray."""

    dim: tuple[Dimension, ...]
    data_offset: int
    data: tuple[float, ...]


def read_float64_multi_array(data: bytes) -> Float64MultiArrayFields:
    r = CdrReader(data)
    n_dims = r.uint32("layout.dim")
    dims = tuple(Dimension(r.string("layout.dim label"), r.uint32("layout.dim size"),
                           r.uint32("layout.dim stride")) for _ in range(n_dims))
    offset = r.uint32("layout.data_offset")
    return Float64MultiArrayFields(dims, offset, r.float64_sequence("data"))


def float64_multi_array_writer(label: str, data, dims=None) -> CdrWriter:
    """One layout dimension {label, size = stride = len(data)}, data_offset 0; or the
    layout ``dims`` as (label, size, stride) triples (``label`` then unused)."""
    n = len(data)
    dims = [(label, n, n)] if dims is None else list(dims)
    w = CdrWriter().uint32(len(dims))
    for dim_label, size, stride in dims:
        w.string(dim_label).uint32(size).uint32(stride)
    return w.uint32(0).float64_sequence(data)


class TrajectoryPointFields(NamedTuple):
    """trajectory_msgs/JointTrajectoryPoint."""

    positions: tuple[float, ...]
    velocities: tuple[float, ...]
    accelerations: tuple[float, ...]
    effort: tuple[float, ...]
    time_from_start_ns: int


class JointTrajectoryFields(NamedTuple):
    """trajectory_msgs/JointTrajectory."""

    stamp_ns: int
    frame_id: str
    joint_names: tuple[str, ...]
    points: tuple[TrajectoryPointFields, ...]


def read_joint_trajectory(data: bytes) -> JointTrajectoryFields:
    r = CdrReader(data)
    stamp, frame = r.stamp_ns("header.stamp"), r.string("header.frame_id")
    names = r.strings("joint_names")
    n_points = r.uint32("points")
    r.require(24 * n_points, "points")  # each point holds four counts and a duration
    points = tuple(TrajectoryPointFields(
        r.float64_sequence("positions"), r.float64_sequence("velocities"),
        r.float64_sequence("accelerations"), r.float64_sequence("effort"),
        r.stamp_ns("time_from_start")) for _ in range(n_points))
    return JointTrajectoryFields(stamp, frame, names, points)


def joint_trajectory_writer(stamp_ns: int, joint_names, points, frame_id: str = "") -> CdrWriter:
    """``points``: (positions, velocities, accelerations, effort, time_from_start_ns) each."""
    w = CdrWriter().stamp_ns(stamp_ns).string(frame_id).strings(joint_names).uint32(len(points))
    for positions, velocities, accelerations, effort, time_from_start_ns in points:
        (w.float64_sequence(positions).float64_sequence(velocities).float64_sequence(accelerations)
         .float64_sequence(effort).stamp_ns(time_from_start_ns))
    return w


def joint_trajectory_point_writer(stamp_ns: int, joint_names, positions, velocities,
                                  accelerations) -> CdrWriter:
    """One point, no effort, time_from_start 0 (the contract's /reference)."""
    return joint_trajectory_writer(stamp_ns, joint_names, [(positions, velocities, accelerations, (), 0)])


class DiagnosticStatusFields(NamedTuple):
    """diagnostic_msgs/DiagnosticStatus."""

    level: int  # OK 0, WARN 1, ERROR 2, STALE 3
    name: str
    message: str
    hardware_id: str
    values: tuple[tuple[str, str], ...]  # KeyValue (key, value) pairs


class DiagnosticArrayFields(NamedTuple):
    """diagnostic_msgs/DiagnosticArray."""

    stamp_ns: int
    frame_id: str
    status: tuple[DiagnosticStatusFields, ...]


def read_diagnostic_array(data: bytes) -> DiagnosticArrayFields:
    r = CdrReader(data)
    stamp, frame = r.stamp_ns("header.stamp"), r.string("header.frame_id")
    n_status = r.uint32("status")
    r.require(17 * n_status, "status")  # a level byte and four counts each
    status = []
    for _ in range(n_status):
        level = r.uint8("status level")
        name, message, hardware_id = (r.string(f"status {what}")
                                      for what in ("name", "message", "hardware_id"))
        n_values = r.uint32("status values")
        r.require(8 * n_values, "status values")
        values = tuple((r.string("key"), r.string("value")) for _ in range(n_values))
        status.append(DiagnosticStatusFields(level, name, message, hardware_id, values))
    return DiagnosticArrayFields(stamp, frame, tuple(status))


def diagnostic_array_writer(stamp_ns: int, status, frame_id: str = "",
                            record_padding: bool = True) -> CdrWriter:
    """``status``: (level, name, message, hardware_id, [(key, value), ...]) each."""
    w = CdrWriter(record_padding).stamp_ns(stamp_ns).string(frame_id).uint32(len(status))
    for level, name, message, hardware_id, values in status:
        w.uint8(level).string(name).string(message).string(hardware_id).uint32(len(values))
        w.string_run([text for pair in values for text in pair])
    return w


def read_clock(data: bytes) -> int:
    """rosgraph_msgs/Clock: the time in nanoseconds."""
    return CdrReader(data).stamp_ns("clock")


def write_clock(stamp_ns: int) -> bytes:
    return CdrWriter().stamp_ns(stamp_ns).bytes()
