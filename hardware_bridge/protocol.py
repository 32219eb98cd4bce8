"""The UDP packet format between the hardware bridge and a rig controller (pure, no rclpy).

Two packet kinds, struct-packed little-endian, each one UDP datagram:

* **state** (rig → bridge, one per rig sample at 1 kHz): rig sample index, rig clock,
  q, q̇, the effort applied over the period that ended at this sample, the GRF (Fx, Fz
  of Eqs. 3–4, the foot's load on the belt), the rig's fault flags, and which command
  was applied with how much round-trip latency (measured on the rig's clock).
* **command** (bridge → rig): the effort [f_hip N, τ_thigh N·m, τ_knee N·m] for the
  newest state, the state sequence number it answers, and the bridge's sample stamp.

Both start with the same header and end with a CRC32 (``zlib.crc32``) of every byte before
it. ``ros2_ws/INTERFACES.md`` ("Rig UDP protocol") is the normative table; the struct
formats below are the implementation of that table.
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass

MAGIC = b"PLEG"
VERSION = 1
KIND_STATE = 1
KIND_COMMAND = 2

# magic, version, kind, total length (bytes), session id, sequence number
HEADER = struct.Struct("<4sBBHII")
# step, rig_time_ns, q[3], dq[3], effort[3], grf (Fx, Fz), faults, cmd_seq, cmd_latency_ns
STATE_BODY = struct.Struct("<QQ3d3d3d2dIII")
# stamp_ns, answers_seq, effort[3], flags
COMMAND_BODY = struct.Struct("<qI3dI")
CRC = struct.Struct("<I")

STATE_SIZE = HEADER.size + STATE_BODY.size + CRC.size
COMMAND_SIZE = HEADER.size + COMMAND_BODY.size + CRC.size
MAX_PACKET_SIZE = max(STATE_SIZE, COMMAND_SIZE)

SEQ_MODULO = 1 << 32
LATENCY_UNKNOWN = 0xFFFFFFFF  # cmd_latency_ns when no command has been applied yet

# Rig fault and status flags (state packets).
FAULT_WATCHDOG = 1 << 0  # no valid command within the rig's own watchdog time: zero effort
FAULT_BAD_PACKET = 1 << 1  # the rig rejected a packet since its previous state
FAULT_OVERRUN = 1 << 2  # the rig missed at least one period since its previous state
RIG_HELD = 1 << 3  # status: the leg is on its stand (not yet enabled by a non-safe command)
FAULT_END_STOP = 1 << 4  # the leg ran into its end stops and is caught there (emulator: until restart)
FAULT_NAMES = {FAULT_WATCHDOG: "watchdog", FAULT_BAD_PACKET: "bad_packet", FAULT_OVERRUN: "overrun",
               RIG_HELD: "held", FAULT_END_STOP: "end_stop"}

# Command flags.
COMMAND_SAFE = 1 << 0  # the bridge's safety layer is holding this effort (zero or damping)
COMMAND_FLAGS_KNOWN = COMMAND_SAFE


class PacketError(ValueError):
    """A datagram that is not a valid packet; ``reason`` is a short key for counters."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(f"{reason}: {message}")
        self.reason = reason


@dataclass(frozen=True)
class StatePacket:
    """One rig sample. Units: m, rad, m/s, rad/s, N, N·m; grf = (Fx, Fz) in N, Eqs. 3–4."""

    session: int
    seq: int
    step: int
    rig_time_ns: int
    q: tuple[float, float, float]
    dq: tuple[float, float, float]
    effort: tuple[float, float, float]
    grf: tuple[float, float]
    faults: int = 0
    cmd_seq: int = 0
    cmd_latency_ns: int = LATENCY_UNKNOWN


@dataclass(frozen=True)
class CommandPacket:
    """One effort command [f_hip N, τ_thigh N·m, τ_knee N·m] answering state ``answers_seq``."""

    session: int
    seq: int
    stamp_ns: int
    answers_seq: int
    effort: tuple[float, float, float]
    flags: int = 0


def _finish(header_and_body: bytes) -> bytes:
    return header_and_body + CRC.pack(zlib.crc32(header_and_body))


def _check_u32(name: str, value: int) -> None:
    if not 0 <= value < SEQ_MODULO:
        raise ValueError(f"{name} must fit in 32 bits, got {value!r}")


def _check_finite(name: str, values) -> None:
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{name} must be finite, got {tuple(values)!r}")


def encode_state(p: StatePacket) -> bytes:
    _check_u32("session", p.session)
    _check_u32("seq", p.seq)
    for name in ("q", "dq", "effort", "grf"):
        _check_finite(name, getattr(p, name))
    head = HEADER.pack(MAGIC, VERSION, KIND_STATE, STATE_SIZE, p.session, p.seq)
    body = STATE_BODY.pack(p.step, p.rig_time_ns, *p.q, *p.dq, *p.effort, *p.grf,
                           p.faults, p.cmd_seq, p.cmd_latency_ns)
    return _finish(head + body)


def encode_command(p: CommandPacket) -> bytes:
    _check_u32("session", p.session)
    _check_u32("seq", p.seq)
    _check_u32("answers_seq", p.answers_seq)
    _check_finite("effort", p.effort)
    if p.flags & ~COMMAND_FLAGS_KNOWN:
        raise ValueError(f"unknown command flags {p.flags:#x}")
    head = HEADER.pack(MAGIC, VERSION, KIND_COMMAND, COMMAND_SIZE, p.session, p.seq)
    body = COMMAND_BODY.pack(p.stamp_ns, p.answers_seq, *p.effort, p.flags)
    return _finish(head + body)


def decode(data: bytes) -> StatePacket | CommandPacket:
    """Parse and validate one datagram; raises PacketError naming what is wrong."""
    if len(data) < HEADER.size + CRC.size:
        raise PacketError("truncated", f"{len(data)} bytes is shorter than a header")
    magic, version, kind, length, session, seq = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise PacketError("bad_magic", f"magic {magic!r}, expected {MAGIC!r}")
    if version != VERSION:
        raise PacketError("bad_version", f"protocol version {version}, this end speaks {VERSION}")
    expected = {KIND_STATE: STATE_SIZE, KIND_COMMAND: COMMAND_SIZE}.get(kind)
    if expected is None:
        raise PacketError("bad_kind", f"packet kind {kind} is neither state nor command")
    if length != expected or len(data) != expected:
        raise PacketError("bad_length", f"{len(data)} bytes (header says {length}), "
                          f"a {'state' if kind == KIND_STATE else 'command'} packet has {expected}")
    (crc,) = CRC.unpack_from(data, expected - CRC.size)
    if crc != zlib.crc32(data[:expected - CRC.size]):
        raise PacketError("bad_crc", "checksum mismatch")
    if kind == KIND_STATE:
        v = STATE_BODY.unpack_from(data, HEADER.size)
        floats = v[2:13]
        if not all(math.isfinite(x) for x in floats):
            raise PacketError("non_finite", "state packet carries NaN or Inf")
        return StatePacket(session, seq, v[0], v[1], v[2:5], v[5:8], v[8:11], v[11:13],
                           v[13], v[14], v[15])
    v = COMMAND_BODY.unpack_from(data, HEADER.size)
    if not all(math.isfinite(x) for x in v[2:5]):
        raise PacketError("non_finite", "command packet carries NaN or Inf")
    if v[5] & ~COMMAND_FLAGS_KNOWN:
        raise PacketError("bad_flags", f"unknown command flags {v[5]:#x}")
    return CommandPacket(session, seq, v[0], v[1], v[2:5], v[5])


def seq_delta(new: int, old: int) -> int:
    """Signed distance new − old of 32-bit sequence numbers, wrap-around aware (RFC 1982)."""
    d = (new - old) % SEQ_MODULO
    return d - SEQ_MODULO if d >= SEQ_MODULO // 2 else d


def seq_next(seq: int) -> int:
    """The sequence number after ``seq``; 0 is skipped (it means "none" in cmd_seq)."""
    return (seq + 1) % SEQ_MODULO or 1


def fault_names(flags: int) -> list[str]:
    names = [name for bit, name in FAULT_NAMES.items() if flags & bit]
    unknown = flags & ~sum(FAULT_NAMES)
    if unknown:
        names.append(f"unknown({unknown:#x})")
    return names
