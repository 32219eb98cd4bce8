"""The rig UDP packet format: round trips, checksum, version, truncated and random bytes."""

import math
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

from hardware_bridge import protocol as P

STATE = P.StatePacket(session=0xDEADBEEF, seq=42, step=41, rig_time_ns=123_456_789_000,
                      q=(0.01, 1.2, 0.3), dq=(-0.1, 0.5, -2.0), effort=(350.0, -12.5, 4.25),
                      grf=(20.0, 100.0), faults=P.FAULT_WATCHDOG, cmd_seq=40, cmd_latency_ns=150_000)
COMMAND = P.CommandPacket(session=7, seq=1000, stamp_ns=41_000_000, answers_seq=42,
                          effort=(1.5, -2.5, 3.5), flags=P.COMMAND_SAFE)


def test_round_trip_state_and_command():
    data = P.encode_state(STATE)
    assert len(data) == P.STATE_SIZE
    assert P.decode(data) == STATE
    data = P.encode_command(COMMAND)
    assert len(data) == P.COMMAND_SIZE
    assert P.decode(data) == COMMAND


def test_layout_is_little_endian_with_header_fields_first():
    data = P.encode_command(COMMAND)
    assert data[:4] == b"PLEG"
    assert data[4] == P.VERSION and data[5] == P.KIND_COMMAND
    assert struct.unpack_from("<HII", data, 6) == (P.COMMAND_SIZE, 7, 1000)
    assert struct.unpack_from("<I", data, len(data) - 4)[0] == zlib.crc32(data[:-4])


@pytest.mark.parametrize("encode,packet", [(P.encode_state, STATE), (P.encode_command, COMMAND)])
def test_every_single_bit_flip_is_rejected(encode, packet):
    data = bytearray(encode(packet))
    for byte in range(len(data)):
        for bit in range(8):
            data[byte] ^= 1 << bit
            with pytest.raises(P.PacketError):
                P.decode(bytes(data))
            data[byte] ^= 1 << bit


def test_wrong_version_is_named():
    data = bytearray(P.encode_state(STATE))
    data[4] = P.VERSION + 1
    data[-4:] = struct.pack("<I", zlib.crc32(bytes(data[:-4])))  # a valid checksum: version still wrong
    with pytest.raises(P.PacketError) as err:
        P.decode(bytes(data))
    assert err.value.reason == "bad_version"
    assert "version" in str(err.value)


@pytest.mark.parametrize("n", [0, 1, 15, 19, P.COMMAND_SIZE - 1, P.STATE_SIZE - 1])
def test_truncated_packets(n):
    data = P.encode_state(STATE)[:n]
    with pytest.raises(P.PacketError) as err:
        P.decode(data)
    assert err.value.reason in {"truncated", "bad_length"}


def test_extra_trailing_bytes_rejected():
    with pytest.raises(P.PacketError) as err:
        P.decode(P.encode_command(COMMAND) + b"\0")
    assert err.value.reason == "bad_length"


def test_non_finite_payload_with_valid_crc_is_rejected():
    head = P.HEADER.pack(P.MAGIC, P.VERSION, P.KIND_COMMAND, P.COMMAND_SIZE, 1, 1)
    body = P.COMMAND_BODY.pack(0, 0, 1.0, math.nan, 0.0, 0)
    data = head + body + struct.pack("<I", zlib.crc32(head + body))
    with pytest.raises(P.PacketError) as err:
        P.decode(data)
    assert err.value.reason == "non_finite"


def test_unknown_command_flags_rejected():
    head = P.HEADER.pack(P.MAGIC, P.VERSION, P.KIND_COMMAND, P.COMMAND_SIZE, 1, 1)
    body = P.COMMAND_BODY.pack(0, 0, 1.0, 2.0, 3.0, 0x80)
    with pytest.raises(P.PacketError) as err:
        P.decode(head + body + struct.pack("<I", zlib.crc32(head + body)))
    assert err.value.reason == "bad_flags"


def test_encoder_refuses_non_finite_and_oversized_fields():
    with pytest.raises(ValueError, match="effort"):
        P.encode_command(P.CommandPacket(1, 1, 0, 0, (0.0, math.inf, 0.0)))
    with pytest.raises(ValueError, match="seq"):
        P.encode_command(P.CommandPacket(1, 1 << 32, 0, 0, (0.0, 0.0, 0.0)))


def test_random_bytes_never_decode_and_never_raise_anything_else():
    rng = np.random.default_rng(6)
    valid = P.encode_state(STATE)
    for _ in range(3000):
        n = int(rng.integers(0, 200))
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        if rng.random() < 0.5 and n >= 6:  # a plausible header, random rest
            data = valid[:6] + data[6:]
        with pytest.raises(P.PacketError):
            P.decode(data)


def test_sequence_arithmetic_wraps():
    assert P.seq_delta(5, 3) == 2
    assert P.seq_delta(3, 5) == -2
    assert P.seq_delta(1, 0xFFFFFFFF) == 2
    assert P.seq_next(0xFFFFFFFF) == 1
    assert P.fault_names(P.FAULT_WATCHDOG | P.FAULT_OVERRUN) == ["watchdog", "overrun"]


def test_sizes_match_the_documented_layout():
    """ros2_ws/INTERFACES.md, "Rig UDP protocol": 16-byte header, 136-byte state, 60-byte command."""
    assert (P.HEADER.size, P.STATE_SIZE, P.COMMAND_SIZE) == (16, 136, 60)
    text = (Path(P.__file__).resolve().parent.parent / "ros2_ws" / "INTERFACES.md").read_text()
    assert "136 (state) or 60 (command)" in text and "| 132 | u32 | `crc32` | of bytes 0–131 |" in text
