"""The UDP packet format between the hardware bridge and a rig controller (pure, no rclpy).

Version 2: every datagram ends with an HMAC-SHA256 tag truncated to 16 bytes (RFC 2104;
RFC 4868's truncation), computed with Python's :mod:`hmac` over every byte before it.
Five packet kinds, struct-packed little-endian, each one UDP datagram:

* **hello** (bridge → rig): opens a session; the bridge's run id and a fresh 16-byte nonce.
  Tagged under the handshake key (derived from the rig's shared key).
* **welcome** (rig → bridge): accepts it; echoes the bridge's nonce, adds a fresh rig
  nonce and the rig's run id. Both ends then derive the session key and the session id
  from the shared key and both nonces (:func:`session_keys`).
* **refuse** (rig → bridge): refuses it with a reason (e.g. bound to another session).
* **state** (rig → bridge, one per rig sample at 1 kHz): rig sample index, rig clock,
  q, q̇, the effort applied over the period that ended at this sample, the GRF (Fx, Fz
  of Eqs. 3–4, the foot's load on the belt), the rig's fault flags, and which command
  was applied with how much round-trip latency (measured on the rig's clock).
* **command** (bridge → rig): the effort [f_hip N, τ_thigh N·m, τ_knee N·m] for the
  newest state, the state sequence number it answers, and the bridge's sample stamp.

States and commands carry the session id and are tagged under the session key, so a
packet of another session (an old run's, a second bridge's) or from anyone without the
key fails. ``ros2_ws/INTERFACES.md`` ("Rig UDP protocol") is the normative table; the
struct formats below are the implementation of that table. The state machines that use
these packets (handshake, windows, counters) are in :mod:`hardware_bridge.link`.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import struct
from dataclasses import dataclass

MAGIC = b"PLEG"
VERSION = 2
KIND_STATE = 1
KIND_COMMAND = 2
KIND_HELLO = 3
KIND_WELCOME = 4
KIND_REFUSE = 5
KIND_NAMES = {KIND_STATE: "state", KIND_COMMAND: "command", KIND_HELLO: "hello",
              KIND_WELCOME: "welcome", KIND_REFUSE: "refuse"}

# magic, version, kind, total length (bytes), session id, sequence number
HEADER = struct.Struct("<4sBBHII")
# step, rig_time_ns, q[3], dq[3], effort[3], grf (Fx, Fz), faults, cmd_seq, cmd_latency_ns
STATE_BODY = struct.Struct("<QQ3d3d3d2dIII")
# stamp_ns, answers_seq, effort[3], flags
COMMAND_BODY = struct.Struct("<qI3dI")
NONCE_SIZE = 16
# bridge nonce, flags (0)
HELLO_BODY = struct.Struct(f"<{NONCE_SIZE}sI")
# bridge nonce (echoed), rig nonce, rig status flags (the state packet's faults bits)
WELCOME_BODY = struct.Struct(f"<{NONCE_SIZE}s{NONCE_SIZE}sI")
# bridge nonce (echoed), reason code
REFUSE_BODY = struct.Struct(f"<{NONCE_SIZE}sI")
TAG_SIZE = 16

BODIES = {KIND_STATE: STATE_BODY, KIND_COMMAND: COMMAND_BODY, KIND_HELLO: HELLO_BODY,
          KIND_WELCOME: WELCOME_BODY, KIND_REFUSE: REFUSE_BODY}
SIZES = {kind: HEADER.size + body.size + TAG_SIZE for kind, body in BODIES.items()}
STATE_SIZE = SIZES[KIND_STATE]
COMMAND_SIZE = SIZES[KIND_COMMAND]
MAX_PACKET_SIZE = max(SIZES.values())

SEQ_MODULO = 1 << 32
LATENCY_UNKNOWN = 0xFFFFFFFF  # cmd_latency_ns when no command has been applied yet
STAMP_LIMIT_NS = (1 << 63) - 1  # stamp_ns is an i64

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
COMMAND_CLOSE = 1 << 1  # the bridge ends the session (with zero effort, SAFE): the rig holds the leg
COMMAND_FLAGS_KNOWN = COMMAND_SAFE | COMMAND_CLOSE

# Refuse reasons.
REFUSE_BUSY = 1  # bound to another session that is live or driving the leg
REFUSE_NOT_PEER = 2  # the rig takes sessions from one configured address only
REFUSE_NAMES = {REFUSE_BUSY: "busy", REFUSE_NOT_PEER: "not_peer"}

_HANDSHAKE_LABEL = b"PLEG/2 handshake key"
_SESSION_LABEL = b"PLEG/2 session key"
_SESSION_ID_LABEL = b"PLEG/2 session id"


class PacketError(ValueError):
    """A datagram that is not a valid packet; ``reason`` is a short key for counters."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(f"{reason}: {message}")
        self.reason = reason


class Mac:
    """HMAC-SHA256 (RFC 2104) under one key, truncated to ``TAG_SIZE`` bytes.

    As RFC 2104 section 4 suggests, the two keyed SHA-256 states (key XOR ipad, key XOR opad,
    padded with Python's :mod:`hmac` tables) are computed once; each tag copies them. The tag
    equals ``hmac.digest(key, data, "sha256")[:16]`` (tests/test_protocol.py checks it) and
    costs 0.8–1.1 µs on a state packet against 1.4–1.6 µs for a copy of a keyed ``hmac.new``
    object (benchmarks/bench_link.py, docs/hardware.md).
    """

    def __init__(self, key: bytes) -> None:
        if not isinstance(key, bytes) or len(key) < 16:
            raise ValueError("a MAC key must be at least 16 bytes")
        block = hashlib.sha256().block_size
        if len(key) > block:
            key = hashlib.sha256(key).digest()
        key = key.ljust(block, b"\0")
        self._inner = hashlib.sha256(key.translate(hmac.trans_36))
        self._outer = hashlib.sha256(key.translate(hmac.trans_5C))

    def tag(self, data: bytes) -> bytes:
        inner = self._inner.copy()
        inner.update(data)
        outer = self._outer.copy()
        outer.update(inner.digest())
        return outer.digest()[:TAG_SIZE]

    def seal(self, data: bytes) -> bytes:
        return data + self.tag(data)

    def verify(self, data: bytes) -> bool:
        """True if the datagram's last ``TAG_SIZE`` bytes are the tag of the rest."""
        return hmac.compare_digest(self.tag(data[:-TAG_SIZE]), data[-TAG_SIZE:])


def handshake_mac(key: bytes) -> Mac:
    """The key hello, welcome and refuse packets are tagged with."""
    return Mac(hmac.digest(key, _HANDSHAKE_LABEL, "sha256"))


def session_keys(key: bytes, bridge_nonce: bytes, rig_nonce: bytes, bridge_run: int,
                 rig_run: int) -> tuple[int, Mac]:
    """The session id and the session's MAC, from the shared key and both ends' fresh
    nonces and run ids: a session nobody saw before, whatever was replayed."""
    ctx = bridge_nonce + rig_nonce + struct.pack("<II", bridge_run, rig_run)
    session_key = hmac.digest(key, _SESSION_LABEL + ctx, "sha256")
    session_id = int.from_bytes(hmac.digest(key, _SESSION_ID_LABEL + ctx, "sha256")[:4], "little")
    return session_id or 1, Mac(session_key)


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


@dataclass(frozen=True)
class HelloPacket:
    """A bridge asking for a session: its run id (``run``), a counter and a fresh nonce."""

    run: int
    seq: int
    nonce: bytes


@dataclass(frozen=True)
class WelcomePacket:
    """The rig accepting the hello with ``bridge_nonce``: its run id and fresh nonce."""

    run: int
    seq: int
    bridge_nonce: bytes
    rig_nonce: bytes
    status: int = 0


@dataclass(frozen=True)
class RefusePacket:
    """The rig refusing the hello with ``bridge_nonce``; ``reason`` a REFUSE_* code."""

    run: int
    seq: int
    bridge_nonce: bytes
    reason: int

    @property
    def reason_name(self) -> str:
        return REFUSE_NAMES.get(self.reason, f"unknown({self.reason})")


Packet = StatePacket | CommandPacket | HelloPacket | WelcomePacket | RefusePacket


def _check_u32(name: str, value: int) -> None:
    if not 0 <= value < SEQ_MODULO:
        raise ValueError(f"{name} must fit in 32 bits, got {value!r}")


def _check_finite(name: str, values) -> None:
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{name} must be finite, got {tuple(values)!r}")


def _check_nonce(name: str, nonce: bytes) -> None:
    if not isinstance(nonce, bytes) or len(nonce) != NONCE_SIZE:
        raise ValueError(f"{name} must be {NONCE_SIZE} bytes")


def _head(kind: int, session: int, seq: int) -> bytes:
    _check_u32("session", session)
    _check_u32("seq", seq)
    return HEADER.pack(MAGIC, VERSION, kind, SIZES[kind], session, seq)


def encode_state(p: StatePacket, mac: Mac, *, session: int | None = None, seq: int | None = None) -> bytes:
    """``session`` and ``seq``, if given, replace the packet's (the rig's link numbers them)."""
    for name in ("q", "dq", "effort", "grf"):
        _check_finite(name, getattr(p, name))
    body = STATE_BODY.pack(p.step, p.rig_time_ns, *p.q, *p.dq, *p.effort, *p.grf,
                           p.faults, p.cmd_seq, p.cmd_latency_ns)
    head = _head(KIND_STATE, p.session if session is None else session, p.seq if seq is None else seq)
    return mac.seal(head + body)


def encode_command(p: CommandPacket, mac: Mac) -> bytes:
    _check_u32("answers_seq", p.answers_seq)
    _check_finite("effort", p.effort)
    if not -STAMP_LIMIT_NS <= p.stamp_ns <= STAMP_LIMIT_NS:
        raise ValueError(f"stamp_ns must fit in an i64, got {p.stamp_ns!r}")
    if p.flags & ~COMMAND_FLAGS_KNOWN:
        raise ValueError(f"unknown command flags {p.flags:#x}")
    body = COMMAND_BODY.pack(p.stamp_ns, p.answers_seq, *p.effort, p.flags)
    return mac.seal(_head(KIND_COMMAND, p.session, p.seq) + body)


def encode_hello(p: HelloPacket, mac: Mac) -> bytes:
    _check_nonce("nonce", p.nonce)
    return mac.seal(_head(KIND_HELLO, p.run, p.seq) + HELLO_BODY.pack(p.nonce, 0))


def encode_welcome(p: WelcomePacket, mac: Mac) -> bytes:
    _check_nonce("bridge_nonce", p.bridge_nonce)
    _check_nonce("rig_nonce", p.rig_nonce)
    _check_u32("status", p.status)
    body = WELCOME_BODY.pack(p.bridge_nonce, p.rig_nonce, p.status)
    return mac.seal(_head(KIND_WELCOME, p.run, p.seq) + body)


def encode_refuse(p: RefusePacket, mac: Mac) -> bytes:
    _check_nonce("bridge_nonce", p.bridge_nonce)
    _check_u32("reason", p.reason)
    return mac.seal(_head(KIND_REFUSE, p.run, p.seq) + REFUSE_BODY.pack(p.bridge_nonce, p.reason))


@dataclass(frozen=True)
class Header:
    kind: int
    session: int
    seq: int


def parse_header(data: bytes) -> Header:
    """The header of one datagram, its length checked against its kind; raises PacketError.
    The tag is not checked here: the receiver picks the key by kind and session first."""
    if len(data) < HEADER.size + TAG_SIZE:
        raise PacketError("truncated", f"{len(data)} bytes is shorter than a header and a tag")
    magic, version, kind, length, session, seq = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise PacketError("bad_magic", f"magic {magic!r}, expected {MAGIC!r}")
    if version != VERSION:
        raise PacketError("bad_version", f"protocol version {version}, this end speaks {VERSION}")
    expected = SIZES.get(kind)
    if expected is None:
        raise PacketError("bad_kind", f"packet kind {kind} is not one of {sorted(KIND_NAMES)}")
    if length != expected or len(data) != expected:
        raise PacketError("bad_length", f"{len(data)} bytes (header says {length}), "
                          f"a {KIND_NAMES[kind]} packet has {expected}")
    return Header(kind, session, seq)


def open_packet(data: bytes, header: Header, mac: Mac) -> Packet:
    """Verify the tag under ``mac``, then decode and validate the body; raises PacketError."""
    if not mac.verify(data):
        raise PacketError("bad_mac", "authentication tag mismatch (wrong key, session or bytes)")
    kind, session, seq = header.kind, header.session, header.seq
    if kind == KIND_STATE:
        v = STATE_BODY.unpack_from(data, HEADER.size)
        if not all(math.isfinite(x) for x in v[2:13]):
            raise PacketError("non_finite", "state packet carries NaN or Inf")
        return StatePacket(session, seq, v[0], v[1], v[2:5], v[5:8], v[8:11], v[11:13],
                           v[13], v[14], v[15])
    if kind == KIND_COMMAND:
        v = COMMAND_BODY.unpack_from(data, HEADER.size)
        if not all(math.isfinite(x) for x in v[2:5]):
            raise PacketError("non_finite", "command packet carries NaN or Inf")
        if v[5] & ~COMMAND_FLAGS_KNOWN:
            raise PacketError("bad_flags", f"unknown command flags {v[5]:#x}")
        return CommandPacket(session, seq, v[0], v[1], v[2:5], v[5])
    if kind == KIND_HELLO:
        nonce, flags = HELLO_BODY.unpack_from(data, HEADER.size)
        if flags:
            raise PacketError("bad_flags", f"unknown hello flags {flags:#x}")
        return HelloPacket(session, seq, nonce)
    if kind == KIND_WELCOME:
        return WelcomePacket(session, seq, *WELCOME_BODY.unpack_from(data, HEADER.size))
    return RefusePacket(session, seq, *REFUSE_BODY.unpack_from(data, HEADER.size))


def decode(data: bytes, mac: Mac) -> Packet:
    """Parse, authenticate and validate one datagram under one key; raises PacketError."""
    return open_packet(data, parse_header(data), mac)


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
