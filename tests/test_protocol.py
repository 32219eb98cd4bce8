"""The rig UDP packet format, version 2: round trips, the HMAC tag, version, truncated and
random bytes."""

import hashlib
import hmac
import math
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

from hardware_bridge import protocol as P

KEY = bytes(range(32))
MAC = P.Mac(KEY)
HS = P.handshake_mac(KEY)
STATE = P.StatePacket(session=0xDEADBEEF, seq=42, step=41, rig_time_ns=123_456_789_000,
                      q=(0.01, 1.2, 0.3), dq=(-0.1, 0.5, -2.0), effort=(350.0, -12.5, 4.25),
                      grf=(20.0, 100.0), faults=P.FAULT_WATCHDOG, cmd_seq=40, cmd_latency_ns=150_000)
COMMAND = P.CommandPacket(session=7, seq=1000, stamp_ns=41_000_000, answers_seq=42,
                          effort=(1.5, -2.5, 3.5), flags=P.COMMAND_SAFE)
HELLO = P.HelloPacket(run=0x1234, seq=3, nonce=bytes(range(16)))
WELCOME = P.WelcomePacket(run=0x5678, seq=1, bridge_nonce=bytes(range(16)), rig_nonce=bytes(range(16, 32)),
                          status=P.RIG_HELD)
REFUSE = P.RefusePacket(run=0x5678, seq=2, bridge_nonce=bytes(range(16)), reason=P.REFUSE_BUSY)
ALL = [(P.encode_state, STATE, MAC), (P.encode_command, COMMAND, MAC), (P.encode_hello, HELLO, HS),
       (P.encode_welcome, WELCOME, HS), (P.encode_refuse, REFUSE, HS)]


def _tag(data: bytes, key: bytes = KEY) -> bytes:
    return hmac.new(key, data, hashlib.sha256).digest()[:16]


@pytest.mark.parametrize("encode,packet,mac", ALL)
def test_round_trip_every_kind(encode, packet, mac):
    data = encode(packet, mac)
    assert len(data) == P.SIZES[P.HEADER.unpack_from(data)[2]]
    assert P.decode(data, mac) == packet


def test_layout_is_little_endian_with_header_first_and_the_tag_last():
    data = P.encode_command(COMMAND, MAC)
    assert data[:4] == b"PLEG"
    assert data[4] == P.VERSION == 2 and data[5] == P.KIND_COMMAND
    assert struct.unpack_from("<HII", data, 6) == (P.COMMAND_SIZE, 7, 1000)
    assert data[-16:] == _tag(data[:-16])  # HMAC-SHA256 of everything before it, first 16 bytes


def test_the_handshake_and_session_keys_are_derived_as_documented():
    """ros2_ws/INTERFACES.md: K_hs = HMAC(K, label), session key and id from both nonces and runs."""
    hs_key = hmac.new(KEY, b"PLEG/2 handshake key", hashlib.sha256).digest()
    data = P.encode_hello(HELLO, HS)
    assert data[-16:] == _tag(data[:-16], hs_key)
    nb, nr = bytes(range(16)), bytes(range(16, 32))
    ctx = nb + nr + struct.pack("<II", 0x1234, 0x5678)
    session, mac = P.session_keys(KEY, nb, nr, 0x1234, 0x5678)
    assert session == int.from_bytes(hmac.new(KEY, b"PLEG/2 session id" + ctx, hashlib.sha256).digest()[:4],
                                     "little")
    session_key = hmac.new(KEY, b"PLEG/2 session key" + ctx, hashlib.sha256).digest()
    assert mac.tag(b"abc") == _tag(b"abc", session_key)


@pytest.mark.parametrize("encode,packet,mac", ALL)
def test_every_single_bit_flip_is_rejected(encode, packet, mac):
    data = bytearray(encode(packet, mac))
    for byte in range(len(data)):
        for bit in range(8):
            data[byte] ^= 1 << bit
            with pytest.raises(P.PacketError):
                P.decode(bytes(data), mac)
            data[byte] ^= 1 << bit


def test_another_key_or_the_handshake_key_is_rejected_as_bad_mac():
    data = P.encode_state(STATE, MAC)
    for mac in (P.Mac(bytes(32)), HS):
        with pytest.raises(P.PacketError) as err:
            P.decode(data, mac)
        assert err.value.reason == "bad_mac"


def test_wrong_version_is_named_and_a_version_1_packet_is_refused():
    data = bytearray(P.encode_state(STATE, MAC))
    data[4] = 3
    data[-16:] = _tag(bytes(data[:-16]))  # a valid tag: the version is still wrong
    with pytest.raises(P.PacketError) as err:
        P.decode(bytes(data), MAC)
    assert err.value.reason == "bad_version" and "version" in str(err.value)
    head = struct.pack("<4sBBHII", b"PLEG", 1, 2, 60, 7, 1)  # version 1: a CRC32 and no tag
    body = struct.pack("<qI3dI", 0, 0, 0.0, 0.0, 0.0, 0)
    with pytest.raises(P.PacketError) as err:
        P.decode(head + body + struct.pack("<I", zlib.crc32(head + body)), MAC)
    assert err.value.reason == "bad_version"


@pytest.mark.parametrize("n", [0, 1, 15, 31, P.COMMAND_SIZE - 1, P.STATE_SIZE - 1])
def test_truncated_packets(n):
    with pytest.raises(P.PacketError) as err:
        P.decode(P.encode_state(STATE, MAC)[:n], MAC)
    assert err.value.reason in {"truncated", "bad_length"}


def test_extra_trailing_bytes_rejected():
    with pytest.raises(P.PacketError) as err:
        P.decode(P.encode_command(COMMAND, MAC) + b"\0", MAC)
    assert err.value.reason == "bad_length"


def _sealed(kind: int, body: bytes) -> bytes:
    head = P.HEADER.pack(P.MAGIC, P.VERSION, kind, P.SIZES[kind], 1, 1)
    return MAC.seal(head + body)


def test_non_finite_payload_with_a_valid_tag_is_rejected():
    with pytest.raises(P.PacketError) as err:
        P.decode(_sealed(P.KIND_COMMAND, P.COMMAND_BODY.pack(0, 0, 1.0, math.nan, 0.0, 0)), MAC)
    assert err.value.reason == "non_finite"
    body = bytearray(P.STATE_BODY.pack(1, 0, *([0.0] * 11), 0, 0, 0))
    body[16:24] = struct.pack("<d", math.inf)
    with pytest.raises(P.PacketError) as err:
        P.decode(_sealed(P.KIND_STATE, bytes(body)), MAC)
    assert err.value.reason == "non_finite"


def test_unknown_flags_rejected():
    with pytest.raises(P.PacketError) as err:
        P.decode(_sealed(P.KIND_COMMAND, P.COMMAND_BODY.pack(0, 0, 1.0, 2.0, 3.0, 0x80)), MAC)
    assert err.value.reason == "bad_flags"
    with pytest.raises(P.PacketError) as err:
        P.decode(_sealed(P.KIND_HELLO, P.HELLO_BODY.pack(bytes(16), 1)), MAC)
    assert err.value.reason == "bad_flags"


def test_encoder_refuses_non_finite_and_oversized_fields():
    with pytest.raises(ValueError, match="effort"):
        P.encode_command(P.CommandPacket(1, 1, 0, 0, (0.0, math.inf, 0.0)), MAC)
    with pytest.raises(ValueError, match="seq"):
        P.encode_command(P.CommandPacket(1, 1 << 32, 0, 0, (0.0, 0.0, 0.0)), MAC)
    with pytest.raises(ValueError, match="stamp_ns"):
        P.encode_command(P.CommandPacket(1, 1, 1 << 63, 0, (0.0, 0.0, 0.0)), MAC)
    with pytest.raises(ValueError, match="nonce"):
        P.encode_hello(P.HelloPacket(1, 1, b"short"), HS)
    with pytest.raises(ValueError, match="16 bytes"):
        P.Mac(b"short key")


def test_random_bytes_never_decode_and_never_raise_anything_else():
    rng = np.random.default_rng(6)
    valid = P.encode_state(STATE, MAC)
    for _ in range(3000):
        n = int(rng.integers(0, 200))
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        if rng.random() < 0.5 and n >= 8:  # a plausible header, random rest
            data = valid[:8] + data[8:]
        with pytest.raises(P.PacketError):
            P.decode(data, MAC)


def test_sequence_arithmetic_wraps():
    assert P.seq_delta(5, 3) == 2
    assert P.seq_delta(3, 5) == -2
    assert P.seq_delta(1, 0xFFFFFFFF) == 2
    assert P.seq_next(0xFFFFFFFF) == 1
    assert P.fault_names(P.FAULT_WATCHDOG | P.FAULT_OVERRUN) == ["watchdog", "overrun"]


def test_sizes_match_the_documented_layout():
    """ros2_ws/INTERFACES.md, "Rig UDP protocol": a 16-byte header and a 16-byte tag around each body."""
    assert P.HEADER.size == 16 and P.TAG_SIZE == 16
    assert P.SIZES == {P.KIND_STATE: 148, P.KIND_COMMAND: 72, P.KIND_HELLO: 52, P.KIND_WELCOME: 68,
                       P.KIND_REFUSE: 52}
    text = (Path(P.__file__).resolve().parent.parent / "ros2_ws" / "INTERFACES.md").read_text()
    assert "148 (state), 72 (command), 52 (hello), 68 (welcome), 52 (refuse)" in text
    assert "| 132 | 16 bytes | `tag` | HMAC-SHA256 of bytes 0–131, first 16 bytes |" in text


@pytest.mark.parametrize("size", [16, 32, 47, 64, 65, 200])
def test_the_tag_is_hmac_sha256_for_any_key_length(size):
    key = bytes(range(size % 256)) + bytes(max(0, size - 256))
    key = (key * 2)[:size]
    for n in (0, 1, 55, 56, 63, 64, 132, 1000):
        data = bytes(range(256))[:n] if n <= 256 else bytes(n)
        assert P.Mac(key).tag(data) == hmac.new(key, data, hashlib.sha256).digest()[:16]
