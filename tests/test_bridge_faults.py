"""Faults the hardware bridge survives, each against the real processes over loopback UDP:
packet loss and delay, a rig restart mid-run (latched, reset by the service), the
controller killed mid-run (the rig sees zero effort within the watchdog time), malformed
and random packets, and a flood. Nothing crashes, nothing unsafe reaches the rig (checked
on the emulator's own record), and the bag stays readable by an independent reader. Each
stack has its own rig key (a fresh 0600 file, handed over in the environment). Every step
waits on what the processes report (/diagnostics, the commands on the wire), never on a
fixed sleep.

Each stack runs in both topologies: distributed, the controller is the real
controller_node where the loop's stability does not matter (loss and delay), and the PD
posture hold (``hardware_bridge.hold``) where the test needs the rig driven for seconds on
a loaded machine (the adaptive 1 kHz controller does not survive repeated late commands
through topics, see docs/hardware.md); composed (``control_loop --plant hardware``), the
adaptive controller answers each rig state in the bridge's own loop. Where the distributed
test kills the controller, the composed one kills the reference node: the controller runs
out of references and its commands stop just the same. ROS domain ids 125–126 and 130–134,
and 185–186 and 190–194 for the composed stacks, are this file's.
"""

from __future__ import annotations

import dataclasses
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
from rig_helpers import (
    LIMITS,
    TOPOLOGIES,
    WATCHDOG_S,
    DiagnosticsWatch,
    Stack,
    assert_nothing_unsafe,
    free_udp_port,
    read_bag,
    released,
    rig_record,
)
from std_srvs.srv import Trigger

from hardware_bridge import protocol as P
from hardware_bridge.link import KEY_FILE_ENV, RigSideLink, read_key_file, write_new_key
from reference_node.node import REFERENCE_SPECS
from rig_emulator.emulator import END_STOPS, command_age_on_rig_time_ns
from rig_emulator.process import REPO, EmulatorProcess

pytestmark = pytest.mark.processes  # starts the stack's processes (make test-fast skips it)

COMPOSED_DOMAIN_OFFSET = 60  # a composed stack's domain: the distributed one's + 60
RATE_HZ = 1000.0  # the stacks' rate (rig_helpers.Stack)
# The references the reference node publishes ahead (s): a composed controller answers this
# long after the node is gone.
LOOKAHEAD_S = next(spec.default for spec in REFERENCE_SPECS if spec.name == "lookahead") / RATE_HZ
# The bridge's position limits just outside the emulator's end stops, for the tests that need
# the rig driven for a while: on a loaded machine the posture hold (and the composed adaptive
# controller) lets the leg drift onto an end stop within tens of commands. The emulator catches
# it there, at its last state inside the stops, so the bridge latches no position fault (which
# would send zero on its own) and goes on forwarding the controller's commands.
END_STOP_LIMITS = tuple(
    f"safety.position_{side}:=[{', '.join(f'{stop[i] + pad:.2f}' for stop in END_STOPS)}]"
    for side, i, pad in (("lower", 0, -0.01), ("upper", 1, 0.01)))


@pytest.fixture(params=TOPOLOGIES)
def topology(request) -> str:
    return request.param


@pytest.fixture
def stack_factory(tmp_path, topology):
    stacks = []

    def make(domain_id: int, *args, **kwargs) -> Stack:
        if topology == "composed":
            domain_id += COMPOSED_DOMAIN_OFFSET
        stack = Stack(tmp_path, domain_id, *args, topology=topology, **kwargs)
        stacks.append(stack)
        return stack.start()

    yield make
    for stack in stacks:
        stack.stop()


# --- the faults -----------------------------------------------------------------------------------

def test_packet_loss_5_percent_and_delay(stack_factory):
    stack = stack_factory(130, 2.0, emulator_args=("--loss", "0.05", "--delay-ms", "1", "--jitter-ms", "0.5",
                                                   "--seed", "6"))
    assert stack.wait_bridge(60) == 0, stack.log("hardware_bridge")[-3000:]
    stack.stop()
    stats = json.loads(stack.stats.read_text())
    assert stats["dropped_in"] > 0 and stats["dropped_out"] > 0
    assert_nothing_unsafe(rig_record(stack))
    bag = read_bag(stack.bag)
    assert bag["counts"]["/joint_states"] > 500
    assert int(bag["bridge"]["states_lost"]) > 0  # the bridge saw (and counted) the loss
    assert bag["bridge"]["final"] == "true"


def test_an_answer_to_sample_0_the_rig_lost_is_asked_for_again_and_the_trial_runs(stack_factory):
    """The rig loses the first two commands that would take the leg off its stand: the bridge
    asks sample 0 again (the leg still on its stand) until the rig has an answer applied, and
    the trial runs to its end. Before, the bridge waited for that answer's effect for ever."""
    stack = stack_factory(125, 1.0, emulator_args=("--lose-start-commands", "2"))
    assert stack.wait_bridge(60) == 0, stack.log("hardware_bridge")[-3000:]
    stack.stop()
    assert json.loads(stack.stats.read_text())["start_commands_lost"] == 2
    record = rig_record(stack)
    assert_nothing_unsafe(record)
    assert np.count_nonzero(record["faults"] & P.RIG_HELD == 0) >= 500  # the leg walked off its stand
    bag = read_bag(stack.bag)
    assert bag["bridge"]["final"] == "true" and int(bag["bridge"]["steps"]) >= 1000


def test_a_rig_that_applies_no_answer_to_sample_0_ends_the_run_saying_so(stack_factory):
    """Every command that would take the leg off its stand is lost: the bridge asks sample 0
    again until ``wait_timeout_s``, then exits 1 naming it; the leg never left its stand.
    (``wait_timeout_s`` also bounds the start-up's wait for the controller's readers and the
    reference node, seconds on a loaded machine: 15 s, not less.)"""
    stack = stack_factory(126, 60.0, emulator_args=("--lose-start-commands", "1000000"),
                          bridge_params=("wait_timeout_s:=15.0",))
    assert stack.wait_bridge(90) == 1
    log = stack.log("hardware_bridge")
    assert "the rig applied none of the answers to sample 0 in 15 s" in log and "Traceback" not in log, log
    stack.stop()
    assert json.loads(stack.stats.read_text())["start_commands_lost"] >= 10  # asked every 0.2 s
    record = rig_record(stack)
    assert np.all(record["faults"] & P.RIG_HELD) and not np.any(record["effort"])


def test_rig_restart_latches_until_reset(stack_factory, tmp_path):
    port = free_udp_port()
    stack = stack_factory(131, 30.0, rig_port=port, controller="hold", bridge_params=END_STOP_LIMITS)
    watch = DiagnosticsWatch(stack.domain_id)
    client = watch.node.create_client(Trigger, "/hardware_bridge/reset_fault")
    try:
        watch.wait_for(released, 40.0, "the leg released by a command")
        stack.rig.proc.kill()  # the rig controller crashes ...
        stack.rig.stop()
        watch.wait_for(lambda d: d["rig_stale"] == "true", 10.0, "the rig silent")
        rig2 = tmp_path / "rig2.npz"
        # ... and reboots
        stack.rig = EmulatorProcess("--record", str(rig2), port=port, key_file=stack.key).start()
        latched = watch.wait_for(lambda d: d["rig_restarts"] == "1", 10.0, "the rig restart")
        # Latched by the restart (END_STOP_LIMITS: a leg caught on an end stop latches nothing).
        assert latched["latched_fault"].startswith("rig restarted"), latched["latched_fault"]
        assert latched["output"] == "position_limit"
        # 300 states of the restarted rig while latched: it stays on its stand.
        watch.wait_for(lambda d: int(d["states_received"]) >= int(latched["states_received"]) + 300, 10.0,
                       "300 states of the restarted rig")
        before_reset = time.monotonic_ns()
        assert client.wait_for_service(timeout_sec=10.0)
        response = watch.spin_until(client.call_async(Trigger.Request()), 10.0)
        assert response is not None and response.success, response
        sent_before = int(watch.latest["commands_sent"])
        # The reset resumes the controller's commands. (How long the hold then keeps the leg
        # within the limits is the loop's timing: on a loaded machine it may fall and latch
        # again, which the latch's own rule makes safe.)
        flowing = watch.wait_for(lambda d: int(d["commands_sent"]) > sent_before, 20.0,
                                 "the controller's commands sent to the restarted rig")
        watch.wait_for(lambda d: int(d["states_received"]) > int(flowing["states_received"]), 10.0,
                       "a report after that")
        assert stack.alive("hardware_bridge"), stack.log("hardware_bridge")[-3000:]
    finally:
        watch.close()
    stack.stop()
    rec2 = dict(np.load(rig2))
    assert_nothing_unsafe(rec2)
    t = rec2["rig_time_ns"]
    # Latched: the restarted rig got zero effort (and stayed on its stand) until the reset ...
    assert np.all(rec2["effort"][t < before_reset] == 0.0)
    # ... and the controller's commands reached it again after the reset.
    assert np.any(rec2["effort"][t > before_reset] != 0.0)
    bag = read_bag(stack.bag)
    assert bag["bridge"]["rig_restarts"] == "1" and int(bag["bridge"]["fault_resets"]) >= 1
    # (Named in the report at the restart: later events may push it out of the last five.)
    assert any(event.startswith("rig restarted") for event in bag["events"]), bag["events"]


def test_controller_killed_rig_sees_zero_within_the_watchdog(stack_factory, topology):
    # END_STOP_LIMITS: a latched bridge sends zero already, so its watchdog would have nothing
    # to do (with the default limits a latch came 0.45 s in, at the earliest seen, and at 50
    # commands with a 38 ms round trip; with limits just inside the end stops, before the kill
    # on a machine whose round trip was 34 ms).
    stack = stack_factory(132, 30.0, controller="hold", bridge_params=END_STOP_LIMITS)
    watch = DiagnosticsWatch(stack.domain_id)
    # Composed, the controller is in the bridge's process: its references go instead.
    victim = "controller_node" if topology == "distributed" else "reference_node"
    try:
        watch.wait_for_commands(50, 40.0)  # killed 50 commands in
        killed_at = time.monotonic_ns()
        stack.procs[victim].kill()
        stack.procs[victim].wait(10)
        # The bridge reports the trip, then 100 more rig states: the rig's record covers the hold.
        tripped = watch.wait_for(lambda d: int(d["watchdog_trips"]) >= 1, 20.0, "a watchdog trip")
        watch.wait_for(lambda d: int(d["states_received"]) >= int(tripped["states_received"]) + 100, 10.0,
                       "100 rig states after the trip")
    finally:
        watch.close()
    assert stack.alive("hardware_bridge"), stack.log("hardware_bridge")[-3000:]
    stack.stop()
    rec = rig_record(stack)
    assert_nothing_unsafe(rec)
    t, effort = rec["rig_time_ns"], rec["effort"]
    active = np.any(effort != 0.0, axis=1)
    assert np.any(active & (t < killed_at)), "the controller never drove the rig before the kill"
    # The rig's view: the controller's last command arrived at last_rx; from then on effort
    # may last at most the watchdog time (+ one period + scheduling slack).
    after = active & (t >= killed_at)
    last_rx = int(rec["cmd_rx_ns"][after].max()) if np.any(after) else killed_at
    last_active = int(t[after].max()) if np.any(after) else killed_at
    print(f"{victim} killed; the last command reached the rig {(last_rx - killed_at) / 1e6:.2f} ms later, "
          f"the rig's effort was zero from {(last_active - killed_at) / 1e6:.2f} ms after the kill")
    # On the rig's time: an emulator stall it froze over (its default, --on-own-stall freeze)
    # is time in which a real rig would not have stalled, and its watchdog does not count it.
    worst = int(command_age_on_rig_time_ns(rec)[after].max()) if np.any(after) else 0
    assert worst <= (WATCHDOG_S + 0.003) * 1e9, (
        f"effort {worst / 1e6:.2f} ms (rig time) after the last command reached the rig")
    # The bridge forwards no backlog (history 1), so the last command is at most one
    # scheduling delay of the bridge late (a loaded machine: bounded loosely).
    if topology == "distributed":
        assert last_rx - killed_at < 0.1e9
    else:
        # Composed, the controller answers until the references it holds run out: a look-ahead
        # of samples, whose sample is the rig's step, so on the rig's steps (a stall of the
        # bridge's process skips samples, one of the emulator's freezes them; wall time
        # stretches under either).
        step = rec["step"]
        steps = int(step[np.searchsorted(t, last_rx)] - step[np.searchsorted(t, killed_at)])
        assert steps < (0.1 + LOOKAHEAD_S) * RATE_HZ, f"{steps} rig steps from the kill to the last command"
    bag = read_bag(stack.bag)
    assert int(bag["bridge"]["watchdog_trips"]) >= 1


def _rig_socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


def test_random_and_malformed_packets_to_the_bridge(tmp_path, topology):
    """The test plays the rig through the rig's own link (RigSideLink, the key in a file):
    1500 valid states, each followed by 2 seeded bad datagrams (3000 in all), counted."""
    key = tmp_path / "rig.key"
    write_new_key(key)
    rig = _rig_socket()
    link = RigSideLink(read_key_file(key), watchdog_s=0.010)
    bridge_log = open(tmp_path / "bridge.log", "w")  # noqa: SIM115
    domain = 133 + (COMPOSED_DOMAIN_OFFSET if topology == "composed" else 0)
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), PYTHONUNBUFFERED="1", **{KEY_FILE_ENV: str(key)})
    params = [f"rig_port={rig.getsockname()[1]}", "wait_for_subscribers=0"]
    if topology == "composed":
        argv = ["control_loop", "--plant", "hardware", *(a for p in params for a in ("--bridge", p)),
                "--controller", "wait_for_subscribers=0"]
    else:
        argv = ["hardware_bridge", "--ros-args", *(a for p in params for a in ("-p", p.replace("=", ":=")))]
    proc = subprocess.Popen([sys.executable, "-m", *argv], cwd=REPO, env=env, stdout=bridge_log,
                            stderr=subprocess.STDOUT)
    rng = np.random.default_rng(1234)
    commands, sent_states, sent_garbage = [], 0, 0
    valid = P.StatePacket(session=0, seq=0, step=0, rig_time_ns=0, q=(0.0, 1.2, 0.3), dq=(0.0, 0.0, 0.0),
                          effort=(0.0, 0.0, 0.0), grf=(0.0, 0.0))
    deadline = time.monotonic() + 60.0  # a bound for a stuck run, not the test's clock
    try:
        while proc.poll() is None and sent_states < 1500:
            assert time.monotonic() < deadline, "the bridge never took the states"
            if select.select([rig], [], [], 0.001)[0]:
                data, addr = rig.recvfrom(2048)
                cmd, reply = link.receive(data, addr, time.monotonic(), held=True)
                if reply is not None:
                    rig.sendto(reply, addr)
                if cmd is not None:
                    commands.append(cmd)  # every command the bridge sends is valid in the session
            if link.peer is None:
                continue
            state, _ = link.seal_state(dataclasses.replace(valid, step=sent_states + 1))
            rig.sendto(state, link.peer)
            sent_states += 1
            for _ in range(2):
                rig.sendto(_garbage(rng, state, link), link.peer)
                sent_garbage += 1
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        code = proc.wait(20)
        bridge_log.close()
        while select.select([rig], [], [], 0)[0]:  # what the bridge sent as it stopped
            data, addr = rig.recvfrom(2048)
            cmd, _ = link.receive(data, addr, time.monotonic(), held=True)
            commands += [cmd] if cmd is not None else []
        rig.close()
    log = (tmp_path / "bridge.log").read_text()
    assert code == 0, log[-3000:]
    assert sent_garbage == 3000 and commands and not link.rejected
    assert commands[-1].flags & P.COMMAND_CLOSE  # the bridge ended its session when stopped
    for cmd in commands:
        assert all(math.isfinite(v) for v in cmd.effort) and np.all(np.abs(cmd.effort) <= LIMITS)
    summary = json.loads(log.split("BRIDGE_SUMMARY ", 1)[1].splitlines()[0])
    assert sum(summary["rejected_packets"].values()) >= 0.8 * sent_garbage  # the rest: lost in the kernel
    assert summary["states_received"] >= 0.8 * sent_states
    assert set(summary["rejected_packets"]) <= {"truncated", "bad_magic", "bad_version", "bad_kind",
                                                "bad_length", "bad_mac", "non_finite", "replay",
                                                "wrong_session"}


def _garbage(rng: np.random.Generator, valid: bytes, link: RigSideLink) -> bytes:
    """Random bytes, truncations, single bit flips, a replay, payloads with a valid tag but
    NaN/Inf, a version-1 packet (CRC32), and states tagged with another key."""
    kind = int(rng.integers(0, 7))
    if kind == 0:
        return rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes()
    if kind == 1:
        return valid[: int(rng.integers(0, len(valid)))]
    if kind == 2:
        data = bytearray(valid)
        i = int(rng.integers(0, len(data)))
        data[i] ^= 1 << int(rng.integers(0, 8))
        return bytes(data)
    if kind == 3:
        return valid  # the same state again
    if kind == 4:
        head = P.HEADER.pack(P.MAGIC, P.VERSION, P.KIND_STATE, P.STATE_SIZE, link.session, 1 << 20)
        body = bytearray(P.STATE_BODY.pack(1, 0, *([0.0] * 11), 0, 0, 0))
        body[16:24] = np.float64(rng.choice([np.nan, np.inf, -np.inf])).tobytes()
        return link._mac.seal(head + bytes(body))  # a rig with the key, sending NaN
    if kind == 5:
        head = struct.pack("<4sBBHII", P.MAGIC, 1, P.KIND_STATE, 136, link.session, 2)
        body = P.STATE_BODY.pack(1, 0, *([0.0] * 11), 0, 0, 0)
        return head + body + struct.pack("<I", zlib.crc32(head + body))
    forged = P.StatePacket(link.session, 1 << 20, 1, 0, (0.0, 1.2, 0.3), (0, 0, 0), (0, 0, 0), (0, 0))
    return P.encode_state(forged, P.Mac(rng.bytes(32)))


def test_flood_of_packets_to_the_bridge_and_the_rig(stack_factory):
    stack = stack_factory(134, 3.0, controller="hold", bridge_params=END_STOP_LIMITS)
    watch = DiagnosticsWatch(stack.domain_id)
    try:
        running = watch.wait_for(released, 40.0, "the leg released by a command")
    finally:
        watch.close()
    flooder = _rig_socket()
    valid_state = P.encode_state(P.StatePacket(9, 1, 1, 0, (0.0, 1.2, 0.3), (0, 0, 0), (0, 0, 0), (0, 0)),
                                 P.Mac(bytes(32)))
    bridge_port = int(running["local"].rsplit(":", 1)[1])
    n, end = 0, time.monotonic() + 1.0
    while n < 200_000 and time.monotonic() < end:  # bounded in count and time, loopback only
        flooder.sendto(valid_state, ("127.0.0.1", bridge_port))  # from the wrong source
        flooder.sendto(b"\0" * 64, ("127.0.0.1", stack.rig.port))
        n += 1
    flooder.close()
    assert stack.wait_bridge(60) == 0, stack.log("hardware_bridge")[-3000:]
    stack.stop()
    assert n > 1000
    assert_nothing_unsafe(rig_record(stack))
    stats = json.loads(stack.stats.read_text())
    assert stats["commands_rejected"].get("bad_magic", 0) > 1000
    bag = read_bag(stack.bag)
    assert int(bag["bridge"]["rejected_packets.wrong_source"]) > 0
    assert bag["counts"]["/joint_states"] > 1000
