"""The rig link, both ends in memory (no sockets, exact times): keys, the handshake, the
windows, and every probe of the rig protocol as a pure case. The same probes over real
sockets and processes are in tests/test_rig_attacks.py."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hardware_bridge import protocol as P
from hardware_bridge.link import (
    KEY_ENV,
    KEY_FILE_ENV,
    PUBLIC_LOOPBACK_KEY,
    REPLAY_BITMAP,
    SEQ_WINDOW,
    Refusal,
    RigKey,
    RigLink,
    RigSideLink,
    SequenceWindow,
    Session,
    parse_key,
    read_key_file,
    resolve_key,
    source_address,
    write_new_key,
)
from rig_emulator.process import REPO

KEY = RigKey(bytes(range(32)), "test")
OTHER_KEY = RigKey(bytes(range(1, 33)), "other")
RIG = ("127.0.0.1", 5005)
BRIDGE = ("127.0.0.1", 40000)
ELSEWHERE = ("127.0.0.1", 40001)
STATE = P.StatePacket(0, 0, step=0, rig_time_ns=0, q=(0.0, 1.2, 0.3), dq=(0.0, 0.0, 0.0),
                      effort=(0.0, 0.0, 0.0), grf=(0.0, 0.0))


def counter_nonce(start: int = 0):
    """Distinct nonces, reproducible (the real ones are os.urandom)."""
    n = [start]

    def nonce(size: int) -> bytes:
        n[0] += 1
        return n[0].to_bytes(size, "little")

    return nonce


class Pair:
    """A bridge's RigLink and a rig's RigSideLink joined by a lossless in-memory wire."""

    def __init__(self, bridge_key=KEY, rig_key=KEY, rig=None, held=True, start=0) -> None:
        self.t = 0.0
        self.bridge = RigLink(bridge_key, RIG, rate_hz=1000.0, nonce=counter_nonce(start))
        self.rig = rig or RigSideLink(rig_key, watchdog_s=0.010, nonce=counter_nonce(start + 1000))
        self.held = held
        self.step = 0
        self.to_rig: list[bytes] = []  # every datagram the bridge sent, for replays

    def to_the_rig(self, data, addr=BRIDGE):
        if data is None:
            return None, None
        self.to_rig.append(data)
        cmd, reply = self.rig.receive(data, addr, self.t, held=self.held)
        event = self.bridge.receive(reply, RIG, self.t) if reply is not None and addr == BRIDGE else None
        return cmd, event

    def handshake(self) -> Session:
        _, event = self.to_the_rig(self.bridge.hello(self.t))
        assert isinstance(event, Session), event
        cmd, _ = self.to_the_rig(self.command((0.0, 0.0, 0.0), safe=True))  # confirms it
        assert cmd is not None and self.rig.session == self.bridge.session
        return event

    def command(self, effort, safe=False):
        return self.bridge.command(effort, safe=safe, stamp_ns=0)

    def state(self, **changes):
        """The rig's next state, sealed, as the bridge receives it."""
        self.step = changes.pop("step", self.step + 1)
        data, _ = self.rig.seal_state(dataclasses.replace(STATE, step=self.step, **changes))
        return data, self.bridge.receive(data, RIG, self.t)


def sealed_state(session: int, mac: P.Mac, seq: int, step: int) -> bytes:
    return P.encode_state(dataclasses.replace(STATE, session=session, seq=seq, step=step), mac)


# --- keys ---------------------------------------------------------------------------------------

def test_key_parsing_and_its_errors():
    assert parse_key("00" * 16, "x") == bytes(16)
    assert parse_key(" 0a0b\n" + "00" * 15, "x") == b"\x0a\x0b" + bytes(15)
    with pytest.raises(ValueError, match="at least 16"):
        parse_key("00" * 15, "the file")
    with pytest.raises(ValueError, match="hex digits"):
        parse_key("not a key at all, this is text", "the file")


def test_key_file_permissions_and_contents_are_checked(tmp_path):
    good = tmp_path / "rig.key"
    write_new_key(good)
    assert oct(good.stat().st_mode & 0o777) == "0o600"
    key = read_key_file(good)
    assert len(key.secret) == 32 and key.authenticated and str(good) in key.source
    with pytest.raises(FileExistsError):
        write_new_key(good)  # never overwrites a key
    good.chmod(0o644)
    with pytest.raises(ValueError, match="chmod 600"):
        read_key_file(good)
    binary = tmp_path / "binary.key"
    binary.write_bytes(bytes(range(256)))
    binary.chmod(0o600)
    with pytest.raises(ValueError, match="not text"):
        read_key_file(binary)
    with pytest.raises(ValueError, match="No such file"):
        read_key_file(tmp_path / "missing.key")
    with pytest.raises(ValueError, match="not a regular file"):
        read_key_file(tmp_path)


def test_key_precedence_and_the_loopback_rule(tmp_path):
    a, b = tmp_path / "a.key", tmp_path / "b.key"
    write_new_key(a)
    write_new_key(b)
    env = {KEY_FILE_ENV: str(b), KEY_ENV: "11" * 16}
    assert resolve_key(str(a), env, "10.0.0.2").secret == read_key_file(a).secret
    assert resolve_key(None, env, "10.0.0.2").secret == read_key_file(b).secret
    assert resolve_key(None, {KEY_ENV: "11" * 16}, "10.0.0.2").secret == b"\x11" * 16
    public = resolve_key(None, {}, "127.0.0.1")
    assert public.secret == PUBLIC_LOOPBACK_KEY and not public.authenticated
    assert "no authentication" in public.describe()
    with pytest.raises(ValueError) as err:
        resolve_key(None, {}, "192.168.1.20")
    assert KEY_FILE_ENV in str(err.value) and "command line" in str(err.value)


def test_key_commands(tmp_path):
    key = tmp_path / "k"
    env = {k: v for k, v in os.environ.items() if k not in (KEY_FILE_ENV, KEY_ENV)}
    run = [sys.executable, "-m", "hardware_bridge.link"]
    r = subprocess.run([*run, "keygen", str(key)], cwd=REPO, env=env, capture_output=True, text=True)
    assert r.returncode == 0 and read_key_file(key).authenticated
    r = subprocess.run([*run, "keygen", str(key)], cwd=REPO, env=env, capture_output=True, text=True)
    assert r.returncode == 2 and "cannot create" in r.stderr
    r = subprocess.run([*run, "check", "192.0.2.7"], cwd=REPO, env=env, capture_output=True, text=True)
    assert r.returncode == 2 and KEY_FILE_ENV in r.stderr
    r = subprocess.run([*run, "check", "192.0.2.7"], cwd=REPO, env=dict(env, **{KEY_FILE_ENV: str(key)}),
                       capture_output=True, text=True)
    assert r.returncode == 0 and "HMAC-SHA256" in r.stdout
    r = subprocess.run([*run, "check", "127.0.0.1"], cwd=REPO, env=env, capture_output=True, text=True)
    assert r.returncode == 0 and "public loopback key" in r.stdout


def test_the_bridge_binds_the_interface_that_routes_to_the_rig():
    assert source_address(("127.0.0.1", 5005)) == "127.0.0.1"
    assert source_address(("127.3.4.5", 5005)) == "127.0.0.1"  # loopback, not 0.0.0.0


# --- the sequence window ------------------------------------------------------------------------

def test_sequence_window_in_order_gaps_replays_and_jumps():
    w = SequenceWindow(max_jump=100)
    assert w.check(0) == "zero_seq"
    assert w.check(1) is None and w.accept(1) == 0
    assert w.check(4) is None and w.accept(4) == 2  # two skipped
    assert w.check(4) == "replay" and w.check(1) == "replay"
    assert w.check(3) == "late"  # never seen, older than the newest: not used
    assert w.check(104) is None and w.check(105) == "seq_jump"
    w.accept(104)
    assert w.check(104 - REPLAY_BITMAP) == "too_old"
    assert w.check(104 + (1 << 31)) == "too_old"  # half the sequence space away: behind, never ahead


def test_sequence_window_wraps_at_32_bits():
    w = SequenceWindow(newest=P.SEQ_MODULO - 2)
    assert w.check(P.SEQ_MODULO - 1) is None
    w.accept(P.SEQ_MODULO - 1)
    assert w.check(1) is None and w.accept(1) == 1  # 0 is skipped by seq_next, counted once here
    assert w.check(P.SEQ_MODULO - 1) == "replay"


# --- the handshake ------------------------------------------------------------------------------

def test_handshake_binds_both_ends_to_one_session_then_states_and_commands_flow():
    pair = Pair()
    assert pair.bridge.command((1.0, 2.0, 3.0), safe=False, stamp_ns=0) is None  # no session yet
    assert pair.rig.seal_state(STATE) is None  # states go to nobody before a session
    event = pair.handshake()
    assert event.held and not event.restart and event.rig_run == pair.rig.run_id
    assert pair.rig.peer == BRIDGE and pair.rig.sessions == 1
    for _ in range(5):
        _, state = pair.state()
        assert isinstance(state, P.StatePacket) and state.session == pair.rig.session
        cmd, _ = pair.to_the_rig(pair.command((1.0, 2.0, 3.0)))
        assert cmd.effort == (1.0, 2.0, 3.0) and cmd.answers_seq == state.seq
    assert pair.bridge.status()["link"] == "up" and pair.bridge.received == 5
    assert not pair.bridge.rejected and not pair.rig.rejected


def test_sessions_are_fresh_each_time_from_both_nonces():
    a, b = Pair(start=0), Pair(start=5000)
    a.handshake()
    b.handshake()
    assert a.rig.session != b.rig.session
    # Same key, same bridge nonce, another rig nonce: another session id and key.
    one = P.session_keys(KEY.secret, bytes(16), bytes(16), 1, 2)
    two = P.session_keys(KEY.secret, bytes(16), b"\1" + bytes(15), 1, 2)
    assert one[0] != two[0] and one[1].tag(b"x") != two[1].tag(b"x")


def test_a_restarted_rig_is_a_new_run_and_the_same_rig_is_not():
    pair = Pair()
    pair.handshake()
    pair.state()
    pair.t = 1.0  # the rig went silent (rebooting): the bridge says hello again
    pair.rig = RigSideLink(KEY, watchdog_s=0.010, nonce=counter_nonce(7000))
    assert pair.handshake().restart
    assert pair.bridge.status()["rig_restarts"] == "1"
    pair.state()
    pair.t = 2.0  # silent again, the same rig (a long network outage)
    assert not pair.handshake().restart
    assert isinstance(pair.state()[1], P.StatePacket)


def test_hellos_only_when_due():
    pair = Pair()
    assert pair.bridge.hello(0.0) is not None
    assert pair.bridge.hello(0.005) is None  # hello_period_s
    pair.t = 0.010
    pair.handshake()
    pair.state()
    pair.t = 0.05
    assert pair.bridge.hello(pair.t) is None  # a session that spoke recently
    assert pair.bridge.hello(0.2) is not None  # silent for more than rehandshake_s


def test_the_rig_takes_a_new_session_only_while_held_and_its_session_silent():
    pair = Pair()
    pair.handshake()
    other = RigLink(KEY, RIG, rate_hz=1000.0, nonce=counter_nonce(9000))  # a second stack, same rig

    def other_hello(t, held):
        _, reply = pair.rig.receive(other.hello(t), ELSEWHERE, t, held=held)
        return other.receive(reply, RIG, t)

    assert other_hello(0.001, held=True) == Refusal("busy")  # the bound bridge is live
    pair.held = False
    pair.to_the_rig(pair.command((5.0, 0.0, 0.0)))
    assert other_hello(1.0, held=False) == Refusal("busy")  # silent, but its leg is off the stand
    assert pair.rig.refused["busy"] == 2 and other.status()["link"] == "refused: busy"
    # The bound bridge itself may re-establish its link with the leg off the stand ...
    pair.t = 1.0
    assert isinstance(pair.handshake(), Session)
    # ... and once its session is silent with the leg held, another bridge may take the rig.
    assert isinstance(other_hello(2.0, held=True), Session)
    confirm = other.command((0.0, 0.0, 0.0), safe=True, stamp_ns=0)
    cmd, _ = pair.rig.receive(confirm, ELSEWHERE, 2.0, held=True)
    assert cmd is not None and pair.rig.peer == ELSEWHERE and pair.rig.sessions == 3
    # The first bridge's commands are now of another session: never applied.
    cmd, _ = pair.to_the_rig(pair.command((9.0, 9.0, 9.0)))
    assert cmd is None and pair.rig.rejected["wrong_session"] == 1


def test_a_replayed_hello_from_elsewhere_cannot_displace_the_bridge_being_welcomed():
    pair = Pair()
    hello = pair.bridge.hello(0.0)
    _, welcome = pair.rig.receive(hello, BRIDGE, 0.0, held=True)
    for i in range(40):  # an old hello of the same key, replayed from other ports meanwhile
        pair.rig.receive(hello, ("127.0.0.1", 50000 + i % 3), 0.0, held=True)
    assert isinstance(pair.bridge.receive(welcome, RIG, 0.0), Session)
    assert pair.rig.receive(pair.command((0.0, 0.0, 0.0), safe=True), BRIDGE, 0.0, held=True)[0] is not None
    assert pair.rig.peer == BRIDGE
    # ... but the replayer itself is answered again (its welcome is useless without the key).
    assert pair.rig.receive(hello, ("127.0.0.1", 50000), 0.0, held=True)[1] is not None


def test_the_link_goes_stale_once_per_silence():
    pair = Pair()
    assert pair.bridge.stale(0.0)
    pair.handshake()
    pair.state()
    assert not pair.bridge.stale(0.010)
    assert pair.bridge.stale(0.0101) and pair.bridge.stale(0.05)
    pair.t = 0.06
    pair.state()
    assert not pair.bridge.stale(0.06) and pair.bridge.stale(0.08)
    assert pair.bridge.status()["rig_stale_events"] == "2" and pair.bridge.status()["link"] == "stale"


def test_close_ends_the_session_and_frees_the_rig():
    pair = Pair()
    pair.handshake()
    cmd, _ = pair.to_the_rig(pair.bridge.command((0.0, 0.0, 0.0), safe=True, stamp_ns=0, close=True))
    assert cmd.flags & P.COMMAND_CLOSE and pair.rig.session is None and pair.rig.peer is None
    assert pair.bridge.command((1.0, 0.0, 0.0), safe=False, stamp_ns=0) is None
    assert pair.bridge.hello(10.0) is None  # a closed link stays closed
    other = RigLink(KEY, RIG, rate_hz=1000.0, nonce=counter_nonce(9000))
    _, reply = pair.rig.receive(other.hello(0.0), ELSEWHERE, pair.t, held=True)
    assert isinstance(other.receive(reply, RIG, pair.t), Session)


def test_a_rig_with_a_fixed_peer_refuses_every_other_address():
    rig = RigSideLink(KEY, watchdog_s=0.01, peer=BRIDGE, nonce=counter_nonce())
    stranger = RigLink(KEY, RIG, rate_hz=1000.0, nonce=counter_nonce(50))
    _, reply = rig.receive(stranger.hello(0.0), ELSEWHERE, 0.0, held=True)
    assert stranger.receive(reply, RIG, 0.0) == Refusal("not_peer")
    assert isinstance(Pair(rig=rig).handshake(), Session)


# --- the probes ---------------------------------------------------------------------------------

def test_forged_commands_never_reach_the_rig():
    """Another socket on the same host: a zero command to release a held leg, efforts at 2x
    the clamp, with every key and session it could know or guess."""
    pair = Pair()
    pair.handshake()
    forger_link = RigLink(OTHER_KEY, RIG, rate_hz=1000.0, nonce=counter_nonce(99))
    public = RigLink(RigKey(PUBLIC_LOOPBACK_KEY, "public"), RIG, rate_hz=1000.0)
    rng = np.random.default_rng(14)
    forged = []
    for i in range(1, 433):
        effort = (10000.0, 600.0, 500.0) if i % 2 else (0.0, 0.0, 0.0)
        session = pair.rig.session if i % 3 else int(rng.integers(1, 1 << 32))
        mac = [P.Mac(OTHER_KEY.secret), P.Mac(PUBLIC_LOOPBACK_KEY), P.handshake_mac(KEY.secret)][i % 3]
        forged.append(P.encode_command(P.CommandPacket(session, i, 0, 0, effort), mac))
    forged.append(forger_link.hello(0.0))
    forged.append(public.hello(0.0))
    for data in forged:
        for addr in (BRIDGE, ELSEWHERE):  # even from the bound peer's own address
            cmd, reply = pair.rig.receive(data, addr, 0.001, held=True)
            assert cmd is None and reply is None
    assert pair.rig.peer == BRIDGE and pair.rig.sessions == 1
    assert sum(pair.rig.rejected.values()) == 2 * len(forged)
    assert set(pair.rig.rejected) <= {"bad_mac", "wrong_session", "wrong_source"}


def test_replayed_packets_of_this_run_and_of_an_old_run_are_rejected():
    old = Pair(start=0)
    old.handshake()
    old.held = False
    for _ in range(70):
        old.to_the_rig(old.command((5000.0, -300.0, -250.0)))
    recorded = list(old.to_rig)  # 71 commands and the hello of the old run
    # The same run: every one again, in order, from the peer's own address.
    for data in recorded:
        assert old.rig.receive(data, BRIDGE, 0.0, held=False)[0] is None
    assert old.rig.rejected["replay"] + old.rig.rejected["too_old"] == len(recorded) - 1
    # A new run of the rig (same key, leg held): the old run's packets, from anywhere.
    new = RigSideLink(KEY, watchdog_s=0.010, nonce=counter_nonce(3000))
    welcomes = 0
    for data in recorded:
        for addr in (BRIDGE, ELSEWHERE):
            cmd, reply = new.receive(data, addr, 0.0, held=True)
            assert cmd is None
            welcomes += reply is not None  # the replayed hello is answered, for a session nobody can use
    assert new.session is None and new.peer is None and welcomes == 2
    assert new.rejected["wrong_session"] + new.rejected["no_session"] == 2 * (len(recorded) - 1)


def test_spoofed_states_with_huge_seq_or_step_are_rejected_and_never_adopted():
    """A rig with the session key (a bug, or a forger who has it): one bad state at a time,
    each followed by the real stream, which is still accepted."""
    pair = Pair()
    pair.handshake()
    for _ in range(10):
        pair.state()
    session, mac = pair.rig.session, pair.rig._mac
    seq, step = pair.bridge.newest_seq, pair.step
    bad = [(seq + (1 << 31), step + 1, "too_old"), (seq + (1 << 31) - 1, step + 1, "seq_jump"),
           (seq + SEQ_WINDOW + 1, step + 1, "seq_jump"), (seq + 1, step + 10_000, "step_jump"),
           (seq + 1, 1 << 42, "step_jump"), (seq + 1, step, "step_back"), (seq, step + 1, "replay")]
    for bad_seq, bad_step, reason in bad:
        before = pair.bridge.rejected[reason]
        spoofed = sealed_state(session, mac, bad_seq % P.SEQ_MODULO, bad_step)
        assert pair.bridge.receive(spoofed, RIG, 0.0) is None
        assert pair.bridge.rejected[reason] == before + 1, reason
        assert pair.bridge.newest_seq == seq  # not adopted
    for _ in range(10):
        assert isinstance(pair.state()[1], P.StatePacket)  # the real stream goes on
    assert pair.bridge.received == 20 and pair.bridge.lost == 0
    # A stalled rig (missed periods up to 1 s) is not a jump; losses are counted, not rejected.
    assert isinstance(pair.state(step=pair.step + 999)[1], P.StatePacket)
    pair.rig._state_seq += 5
    assert isinstance(pair.state()[1], P.StatePacket) and pair.bridge.lost == 5


def test_forged_states_and_handshake_replies_are_rejected_by_the_bridge():
    pair = Pair()
    hello = pair.bridge.hello(0.0)
    welcome = pair.rig.receive(hello, BRIDGE, 0.0, held=True)[1]
    tampered = bytearray(welcome)
    tampered[-20] ^= 1  # the rig's nonce
    assert pair.bridge.receive(bytes(tampered), RIG, 0.0) is None
    assert pair.bridge.receive(welcome, ELSEWHERE, 0.0) is None
    stranger = RigSideLink(OTHER_KEY, watchdog_s=0.01, nonce=counter_nonce(1))
    assert stranger.receive(hello, BRIDGE, 0.0, held=True) == (None, None)  # another key: no answer at all
    assert stranger.rejected == {"bad_mac": 1}
    assert isinstance(pair.bridge.receive(welcome, RIG, 0.0), Session)
    assert pair.bridge.receive(welcome, RIG, 0.0) is None  # a repeat: ignored, not counted
    other = RigSideLink(KEY, watchdog_s=0.01, nonce=counter_nonce(2))
    assert pair.bridge.receive(other.receive(hello, BRIDGE, 0.0, held=True)[1], RIG, 0.0) is None
    forged_state = P.encode_state(dataclasses.replace(STATE, session=pair.bridge.session, seq=1, step=1),
                                  P.Mac(OTHER_KEY.secret))
    assert pair.bridge.receive(forged_state, RIG, 0.0) is None
    assert pair.bridge.rejected == {"bad_mac": 2, "wrong_source": 1, "stale_handshake": 1}
    assert pair.bridge.handshakes == 1


@settings(max_examples=300, deadline=None)
@given(data=st.binary(min_size=0, max_size=200), prefix=st.sampled_from([0, 4, 6, 8, 16]),
       kind=st.sampled_from(sorted(P.SIZES)))
def test_random_datagrams_never_get_through_and_never_raise(data, prefix, kind):
    pair = Pair()
    pair.handshake()
    head = P.HEADER.pack(P.MAGIC, P.VERSION, kind, P.SIZES[kind], pair.rig.session, 2)[:prefix]
    datagram = (head + data)[:P.SIZES[kind]] if prefix else data
    assert pair.rig.receive(datagram, BRIDGE, 0.0, held=True) == (None, None)
    assert pair.bridge.receive(datagram, RIG, 0.0) is None
