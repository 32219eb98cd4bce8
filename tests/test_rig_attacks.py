"""The rig protocol probed as an attacker on loopback and as a careless user, against the
real processes (the emulator, the bridge) over loopback UDP, each probe with its outcome
asserted.

- forged commands from another socket: at a held leg, and during a run;
- an old run's commands replayed at a rig that was started again;
- a fuzzed stream of the bridge's own commands, mutated;
- spoofed states with huge seq and step (a rig that has the key) and forged states;
- a second stack, and a stale bridge, pointed at a rig in use.

The pure versions of the same cases are in tests/test_link.py.
"""

from __future__ import annotations

import json
import math
import os
import select
import signal
import socket
import struct
import subprocess
import sys
import time
import zlib

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rig_helpers import (
    LIMITS,
    DiagnosticsWatch,
    FakeRig,
    Stack,
    bridge_summary,
    interrupt,
    released,
    rig_record,
    start_bridge,
)
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from hardware_bridge import protocol as P
from hardware_bridge.link import PUBLIC_LOOPBACK_KEY, RigLink, Session, read_key_file, write_new_key
from hardware_bridge.node import HardwareBridge
from rig_emulator.peer import hold_posture
from rig_emulator.process import REPO, EmulatorProcess
from stack_common import contract as c
from stack_common.conversions import command_msg

pytestmark = pytest.mark.processes  # starts the stack's processes (make test-fast skips it)

FORGED_EFFORT = (10000.0, 600.0, 500.0)  # twice the bridge's clamp


def _socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


def _forgeries(rng: np.random.Generator, n: int, session: int | None = None) -> list[bytes]:
    """What a process on the same host can send without the key: version-1 commands (the
    CRC32 format), version-2 commands and hellos under the public key or a guessed key,
    for the given or guessed session ids; zero effort (to release a held leg) or 2x the clamp."""
    out = []
    for i in range(n):
        effort = FORGED_EFFORT if i % 2 else (0.0, 0.0, 0.0)
        sid = session if session is not None and i % 3 else int(rng.integers(1, 1 << 32))
        kind = i % 4
        if kind == 0:
            head = struct.pack("<4sBBHII", P.MAGIC, 1, P.KIND_COMMAND, 60, sid, i + 1)
            body = P.COMMAND_BODY.pack(0, 0, *effort, 0)
            out.append(head + body + struct.pack("<I", zlib.crc32(head + body)))
        elif kind == 3 and i % 8 == 3:
            hello = P.HelloPacket(sid, i + 1, rng.bytes(16))
            out.append(P.encode_hello(hello, P.handshake_mac(PUBLIC_LOOPBACK_KEY)))
        else:
            mac = P.Mac(PUBLIC_LOOPBACK_KEY) if kind == 1 else P.Mac(rng.bytes(32))
            out.append(P.encode_command(P.CommandPacket(sid, i + 1, 0, 0, effort), mac))
    return out


def _send_paced(sock: socket.socket, datagrams: list[bytes], addr) -> None:
    """One datagram per millisecond: the receiver drains its socket every period, so its
    buffer (~250 datagrams) overflows only if it stalls for a quarter of a second."""
    for data in datagrams:
        sock.sendto(data, addr)
        select.select([], [], [], 0.001)


class Bridge:
    """The test as the bridge, through the bridge's own link (RigLink) on its own socket."""

    def __init__(self, rig: EmulatorProcess, key_file) -> None:
        self.sock = _socket()
        self.addr = (rig.host, rig.port)
        self.link = RigLink(read_key_file(key_file), self.addr, rate_hz=1000.0)
        self.sent: list[bytes] = []

    def send(self, data: bytes) -> None:
        self.sent.append(data)
        self.sock.sendto(data, self.addr)

    def command(self, effort, safe=False) -> bytes:
        data = self.link.command(effort, safe=safe, stamp_ns=0)
        self.send(data)
        return data

    def next_state(self, timeout_s: float = 10.0) -> P.StatePacket:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if select.select([self.sock], [], [], 0.01)[0]:
                data, addr = self.sock.recvfrom(2048)
                event = self.link.receive(data, addr, time.monotonic())
                if isinstance(event, P.StatePacket):
                    return event
        pytest.fail(f"no state from the rig: {self.link.status()}")

    def welcome(self, timeout_s: float = 10.0) -> Session:
        """Hellos until the rig welcomes one (its loop is running); the session is not bound
        until ``confirm``."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            hello = self.link.hello(time.monotonic())
            if hello is not None:
                self.send(hello)
            if select.select([self.sock], [], [], 0.005)[0]:
                data, addr = self.sock.recvfrom(2048)
                event = self.link.receive(data, addr, time.monotonic())
                if isinstance(event, Session):
                    return event
        pytest.fail(f"no session with the rig: {self.link.status()}")

    def confirm(self) -> None:
        self.command((0.0, 0.0, 0.0), safe=True)

    def connect(self, timeout_s: float = 10.0) -> Session:
        session = self.welcome(timeout_s)
        self.confirm()
        return session

    def states_then_drained(self, n: int = 20) -> P.StatePacket:
        """``n`` more states: the rig has handled what reached it before (it drains its
        socket between ticks)."""
        for _ in range(n):
            state = self.next_state()
        return state

    def close(self) -> None:
        self.sock.close()


def _new_key(path):
    write_new_key(path)
    return path


# --- forged commands --------------------------------------------------------------------------------

def test_forged_commands_from_another_socket_never_release_a_held_leg(tmp_path):
    """One forged zero command would release a held leg off its stand. Here the leg is held
    with a bridge waiting for its controller (only SAFE commands), the forger sending two
    datagrams per rig state (so the count is exact), from another socket."""
    key = _new_key(tmp_path / "rig.key")
    stats, rec = tmp_path / "rig.json", tmp_path / "rig.npz"
    forged = _forgeries(np.random.default_rng(1), 432)
    with EmulatorProcess("--stats", str(stats), "--record", str(rec), key_file=key) as rig:
        attacker = _socket()
        bridge = Bridge(rig, key)
        bridge.connect()
        for i in range(0, len(forged), 2):
            bridge.next_state()
            for data in forged[i:i + 2]:
                attacker.sendto(data, (rig.host, rig.port))
            bridge.confirm()  # the bridge's SAFE hold, one per state
        last = bridge.states_then_drained()
        heard = select.select([attacker], [], [], 0)[0]
        attacker.close()
        bridge.close()
    assert last.faults & P.RIG_HELD and last.effort == (0.0, 0.0, 0.0)  # still on its stand
    assert not heard, "the rig sent something to the forger"
    summary = json.loads(stats.read_text())
    rejected = summary["commands_rejected"]
    assert sum(rejected.values()) == len(forged), rejected
    assert set(rejected) == {"bad_version", "bad_mac", "wrong_session"}, rejected
    assert summary["sessions"] == 1  # the test's own
    log = dict(np.load(rec))
    assert np.all(log["faults"] & P.RIG_HELD) and np.all(log["effort"] == 0.0)


def test_forged_commands_during_a_run_are_never_applied(tmp_path):
    """432 forged commands during a run, twice the clamp or zero: none applied, no state to
    the forger."""
    stack = Stack(tmp_path, 160, 4.0, controller="hold").start()
    watch = DiagnosticsWatch(160)
    try:
        watch.wait_for(released, 40.0, "the leg released by a command")
        attacker = _socket()
        session = None  # the forger does not know it: guessed, and the header of a real one
        forged = _forgeries(np.random.default_rng(2), 432, session)
        _send_paced(attacker, forged, (stack.rig.host, stack.rig.port))
        assert stack.wait_bridge(60) == 0, stack.log("hardware_bridge")[-3000:]
        heard = 0
        while select.select([attacker], [], [], 0)[0]:
            attacker.recv(2048)
            heard += 1
        attacker.close()
    finally:
        watch.close()
        stack.stop()
    assert heard == 0, f"{heard} datagrams went to the forger"
    record = rig_record(stack)
    assert np.all(np.abs(record["effort"]) <= LIMITS)
    assert not np.any(np.all(record["effort"] == FORGED_EFFORT, axis=1))
    summary = json.loads(stack.stats.read_text())
    rejected = summary["commands_rejected"]
    assert rejected.get("bad_mac", 0) + rejected.get("bad_version", 0) + rejected.get("wrong_session", 0) \
        >= 0.8 * len(forged), rejected
    # One bridge run: its sessions (more than one if it stalled past 0.1 s and re-established
    # its own link on the loaded machine), closed once.
    assert summary["sessions"] >= 1 and summary["closes"] == 1


# --- replay -------------------------------------------------------------------------------------

def test_an_old_runs_commands_replayed_at_a_restarted_rig_release_nothing(tmp_path):
    """An old run's 71 commands ([5000, -300, -250]) replayed at the rig started again with the
    same key: all rejected, the leg stays held."""
    key = _new_key(tmp_path / "rig.key")
    with EmulatorProcess(key_file=key) as rig:
        old = Bridge(rig, key)
        old.connect()
        for _ in range(70):
            old.next_state()
            old.command((5000.0, -300.0, -250.0))
        recorded = list(old.sent)  # the hello(s), the SAFE confirm and 70 commands
    port = rig.port
    stats, rec = tmp_path / "rig2.json", tmp_path / "rig2.npz"
    with EmulatorProcess("--stats", str(stats), "--record", str(rec), port=port, key_file=key) as rig2:
        probe = Bridge(rig2, key)
        probe.welcome()  # the rig runs (its session waits for the probe's first command)
        _send_paced(old.sock, recorded, (rig2.host, rig2.port))  # from the old bridge's own port
        attacker = _socket()
        _send_paced(attacker, recorded, (rig2.host, rig2.port))  # and from another one
        probe.confirm()
        last = probe.states_then_drained()
        old.close()
        attacker.close()
        probe.close()
    assert last.faults & P.RIG_HELD and last.effort == (0.0, 0.0, 0.0)
    summary = json.loads(stats.read_text())
    rejected = summary["commands_rejected"]
    commands = sum(1 for data in recorded if data[5] == P.KIND_COMMAND)
    assert commands == 71
    assert rejected.get("no_session", 0) + rejected.get("wrong_session", 0) == 2 * commands, rejected
    assert summary["sessions"] == 1  # the probe's; the replayed hello's welcome opened nothing
    log = dict(np.load(rec))
    assert np.all(log["effort"] == 0.0)


def test_a_fuzzed_stream_of_the_bridges_own_commands_is_rejected_packet_by_packet(tmp_path):
    """Each valid command followed by a mutation of it: a bit flip, a truncation, a replay,
    another session's id, another key, a NaN under the session's own key. The rig applies the
    valid ones and rejects every mutation (counted exactly: one socket, first in, first out)."""
    key = _new_key(tmp_path / "rig.key")
    stats, rec = tmp_path / "rig.json", tmp_path / "rig.npz"
    rng = np.random.default_rng(3)
    valid = set()
    mutated = 0
    with EmulatorProcess("--stats", str(stats), "--record", str(rec), key_file=key) as rig:
        b = Bridge(rig, key)
        b.connect()
        older = []
        state = b.next_state()
        for _ in range(600):
            effort = tuple(float(v) for v in hold_posture(state))  # keeps the leg in its travel
            valid.add(effort)
            data = b.command(effort)
            older.append(data)
            b.send(_mutate(rng, data, older, b.link))
            mutated += 1
            state = b.next_state()
        last_seq = b.link.command_seq  # everything before it was handled once it is applied
        while state.cmd_seq != last_seq:
            assert not state.faults & P.FAULT_END_STOP, "the leg left its travel"
            state = b.next_state()
        b.close()
    summary = json.loads(stats.read_text())
    assert sum(summary["commands_rejected"].values()) == mutated, summary["commands_rejected"]
    applied = {tuple(e) for e in dict(np.load(rec))["effort"].tolist()}
    assert len(applied) > 100 and applied <= valid | {(0.0, 0.0, 0.0)}


def _mutate(rng: np.random.Generator, data: bytes, older: list[bytes], link: RigLink) -> bytes:
    kind = int(rng.integers(0, 6))
    if kind == 0:
        flipped = bytearray(data)
        flipped[int(rng.integers(0, len(data)))] ^= 1 << int(rng.integers(0, 8))
        return bytes(flipped)
    if kind == 1:
        return data[: int(rng.integers(0, len(data)))]
    if kind == 2:
        return older[int(rng.integers(0, len(older)))]  # a replay (the newest too)
    head, body = data[:P.HEADER.size], data[P.HEADER.size:-P.TAG_SIZE]
    if kind == 3:
        other = P.HEADER.pack(P.MAGIC, P.VERSION, P.KIND_COMMAND, P.COMMAND_SIZE,
                              link.session ^ int(rng.integers(1, 1 << 32)), 1 << 20)
        return link._mac.seal(other + body)  # another session's id (tagged with this key)
    if kind == 4:
        return P.Mac(rng.bytes(32)).seal(head + body)
    seq = (P.HEADER.unpack_from(data)[5] + 1 + int(rng.integers(0, 5))) % P.SEQ_MODULO
    nan = P.COMMAND_BODY.pack(0, 0, math.nan, 0.0, 0.0, 0)
    return link._mac.seal(P.HEADER.pack(P.MAGIC, P.VERSION, P.KIND_COMMAND, P.COMMAND_SIZE, link.session, seq)
                          + nan)


# --- a second stack, a stale bridge -------------------------------------------------------------

def test_a_second_stack_pointed_at_a_rig_in_use_is_refused_and_the_run_goes_on(tmp_path):
    stack = Stack(tmp_path, 161, 60.0, controller="hold").start()  # stopped by the test
    watch = DiagnosticsWatch(161)
    second_log = tmp_path / "second_bridge.log"
    try:
        watch.wait_for(released, 40.0, "the leg released by a command")
        # The same rig (and so the same key), another stack: its bridge gives up with the reason.
        second = start_bridge(second_log, 162, stack.rig.port, stack.key, "wait_for_subscribers:=0",
                              "wait_timeout_s:=3.0")
        code = second.wait(60)
        after = watch.wait_for(lambda d: True, 10.0, "a report after the second bridge gave up")
        watch.wait_for(lambda d: int(d["states_received"]) > int(after["states_received"]), 10.0,
                       "states still flowing")
        assert stack.alive("hardware_bridge"), stack.log("hardware_bridge")[-3000:]
    finally:
        watch.close()
        stack.stop()
    assert code == 1, second_log.read_text()[-3000:]
    assert "no session with the rig" in second_log.read_text() and "refused: busy" in second_log.read_text()
    theirs = bridge_summary(second_log)
    assert theirs["rig_sessions"] == 0 and theirs["rig_refusals"]["busy"] >= 1 and theirs["steps"] == 0
    ours = bridge_summary(stack.tmp / "hardware_bridge.log")
    assert ours["rig_restarts"] == 0 and ours["end_reason"] is None
    rig = json.loads(stack.stats.read_text())
    assert rig["handshakes_refused"]["busy"] >= 1


def test_a_stale_bridge_cannot_take_the_rig_back_from_the_new_run(tmp_path):
    """Bridge A holds a session with the leg on its stand, then stalls (SIGSTOP). A new run's
    bridge B takes the rig (A's session silent, leg held) and drives the leg. A wakes up
    (SIGCONT): its commands are of a dead session and its hellos are refused; B's run ends
    as if A never existed."""
    key = _new_key(tmp_path / "rig.key")
    stats, rec = tmp_path / "rig.json", tmp_path / "rig.npz"
    a_log, b_log, hold_log = tmp_path / "a.log", tmp_path / "b.log", tmp_path / "hold.log"
    with EmulatorProcess("--stats", str(stats), "--record", str(rec), key_file=key) as rig:
        a = start_bridge(a_log, 163, rig.port, key, "wait_for_subscribers:=0")
        watch_a = DiagnosticsWatch(163)
        watch_b = DiagnosticsWatch(164)
        b = hold = None
        try:
            watch_a.wait_for(lambda d: d["link"] == "up", 40.0, "bridge A's session")
            a.send_signal(signal.SIGSTOP)
            hold = _start_hold(hold_log, 164)
            # (The posture hold reads /joint_states only, and there is no recorder to read /grf.)
            b = start_bridge(b_log, 164, rig.port, key, "wait_for_subscribers:=0", "duration_s:=3.0")
            watch_b.wait_for(released, 40.0, "bridge B's command releasing the leg")
            a.send_signal(signal.SIGCONT)
            refused = watch_a.wait_for(lambda d: int(d.get("refusals.busy", "0")) >= 1, 20.0,
                                       "bridge A refused")
            interrupt(a)  # before B ends its session: a free rig would take A again
            assert b.wait(60) == 0, b_log.read_text()[-3000:]
        finally:
            watch_a.close()
            watch_b.close()
            a.send_signal(signal.SIGCONT)
            for proc in (a, b, hold):
                if proc is not None:
                    interrupt(proc)
    assert refused["link"] != "up"
    # (A bridge that stalls past 0.1 s re-establishes its own session: more than one is fine.)
    ours = bridge_summary(b_log)
    assert ours["rig_restarts"] == 0 and ours["steps"] >= 3000 and ours["end_reason"] is None
    summary = json.loads(stats.read_text())
    assert summary["sessions"] >= 2 and summary["handshakes_refused"]["busy"] >= 1
    assert summary["commands_rejected"].get("wrong_session", 0) >= 1
    assert np.all(np.abs(dict(np.load(rec))["effort"]) <= LIMITS)


def _start_hold(log, domain_id: int) -> subprocess.Popen:
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id), PYTHONUNBUFFERED="1")
    with open(log, "w") as out:
        return subprocess.Popen([sys.executable, "-m", "hardware_bridge.hold"], cwd=REPO, env=env,
                                stdout=out, stderr=subprocess.STDOUT)


# --- spoofed and forged states (in-process bridge, the test playing the rig) --------------------

@pytest.fixture
def trial():
    """The bridge in-process for a 1 s trial in front of a FakeRig; the test publishes the
    controller's commands and records every /joint_states stamp."""
    rig = FakeRig()
    context = Context()
    rclpy.init(context=context, domain_id=165)
    node = HardwareBridge(context=context, parameter_overrides=[
        Parameter("rig_port", value=rig.port), Parameter("wait_for_subscribers", value=0),
        Parameter("duration_s", value=1.0)])
    test = rclpy.create_node("attack_test", context=context)
    pub = test.create_publisher(Float64MultiArray, c.COMMANDS, c.COMMAND_QOS)
    stamps: list[float] = []
    positions: list[tuple] = []

    def on_state(msg):
        stamps.append(msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9)
        positions.append(tuple(msg.position))

    test.create_subscription(JointState, c.JOINT_STATES, on_state, c.STATE_QOS)
    diags: list = []
    test.create_subscription(DiagnosticArray, c.DIAGNOSTICS, diags.append, c.DIAGNOSTICS_QOS)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    executor.add_node(test)

    def spin_until(predicate, timeout_s: float = 30.0) -> None:
        end = time.monotonic() + timeout_s
        while not predicate():
            assert time.monotonic() < end, "timed out"
            executor.spin_once(timeout_sec=0.005)

    def start_trial(node, pub) -> None:
        """The controller answers sample 0 (again, until it is matched and heard): the clock runs."""
        end = time.monotonic() + 30.0
        while node.k < 1:
            assert time.monotonic() < end, "the trial never started"
            pub.publish(command_msg([1.0, 0.0, 0.0]))
            executor.spin_once(timeout_sec=0.01)

    yield node, rig, pub, spin_until, start_trial, stamps, positions
    executor.shutdown()
    node.destroy_node()
    test.destroy_node()
    rclpy.shutdown(context=context)
    rig.close()


def test_spoofed_states_with_huge_seq_or_step_neither_deafen_nor_end_nor_crash_the_bridge(trial):
    """A rig with the key sends, mid-trial, one state each with seq + 2^31 (must not deafen the
    bridge), step + 10 000 (must not end the trial), step 2^42 (must not crash the UDP thread)
    and more."""
    node, rig, pub, spin_until, start_trial, stamps, _ = trial
    start_trial(node, pub)
    spin_until(lambda: node.k >= 100)
    spoofs = [{"seq_ahead": 1 << 31}, {"seq_ahead": (1 << 31) - 1}, {"seq_ahead": (1 << 16) + 1},
              {"step_ahead": 10_000}, {"step": 1 << 42}, {"step_ahead": 0}]
    for spoof in spoofs:
        sent = len(rig.spoofed)
        rig.inject(**spoof)
        spin_until(lambda sent=sent: len(rig.spoofed) > sent)
    spin_until(node.done.done)
    assert node.done.result() == 0 and node.end_reason is None
    assert node._io.is_alive()  # the UDP thread survived every one
    summary = node.summary()
    assert summary["steps"] == 1000 and summary["rig_restarts"] == 0
    rejected = summary["rejected_packets"]
    # (A bridge starved past 0.1 s on a loaded machine re-establishes its session: the old
    # session's states still on their way are then wrong_session, counted apart.)
    expected = {"too_old": 1, "seq_jump": 2, "step_jump": 2, "step_back": 1}
    assert {reason: rejected.get(reason, 0) for reason in expected} == expected, rejected
    assert set(rejected) <= set(expected) | {"wrong_session"}, rejected
    # The published trial: t_k = k / 1000 s on the grid of 1000 samples, no jump. Only a
    # re-established session loses samples: the old session's states rejected on their way.
    spin_until(lambda: stamps and max(stamps) >= 0.999, 10.0)
    ks = sorted({round(t * 1000) for t in stamps})
    assert all(abs(t * 1000 - round(t * 1000)) < 1e-6 for t in stamps)
    missing = sorted(set(range(1000)) - set(ks))
    assert set(ks) <= set(range(1000)), (ks[:5], ks[-5:])
    lost_to_resession = rejected.get("wrong_session", 0) if summary["rig_sessions"] > 1 else 0
    assert len(missing) <= lost_to_resession, (missing, summary["rig_sessions"], rejected)


def test_forged_states_from_another_socket_are_never_published(trial):
    node, rig, pub, spin_until, start_trial, _, positions = trial
    start_trial(node, pub)
    spin_until(lambda: node.k >= 50)
    bridge_port = node.local_port
    attacker = _socket()
    rng = np.random.default_rng(4)
    forged_q = (0.1, 2.0, 1.0)
    forged = []
    for i in range(300):
        state = P.StatePacket(node.link.session, node.link.newest_seq + 1 + i, node.k + 2 + i, 0, forged_q,
                              (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0))
        mac = P.Mac(PUBLIC_LOOPBACK_KEY) if i % 2 else P.Mac(rng.bytes(32))
        forged.append(P.encode_state(state, mac))
    # From another socket (what an unprivileged process can do), and from the rig's own address
    # (what a forger who can spoof a source address can do).
    _send_paced(attacker, forged, ("127.0.0.1", bridge_port))
    attacker.sendto(rig.last_sent, ("127.0.0.1", bridge_port))  # a real state, copied
    _send_paced(rig.sock, forged, ("127.0.0.1", bridge_port))
    spin_until(node.done.done)
    attacker.close()
    assert node.done.result() == 0
    assert all(q[:3] != forged_q for q in positions)
    summary = node.summary()
    rejected = summary["rejected_packets"]
    assert rejected.get("wrong_source", 0) >= 0.8 * len(forged) + 1, rejected
    # From the rig's address: a bad tag; or, once a starved bridge re-established its session,
    # a session no longer current (checked before the tag).
    resession = rejected.get("wrong_session", 0) if summary["rig_sessions"] > 1 else 0
    spoofed = rejected.get("bad_mac", 0) + resession
    assert spoofed >= 0.8 * len(forged), rejected
