"""The rig emulator as its own process, over loopback UDP only (127.0.0.1). The rig's
strictness against forgery, replay and other bridges: tests/test_rig_attacks.py."""

import json
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from hardware_bridge import protocol as P
from hardware_bridge.link import KEY_ENV, KEY_FILE_ENV
from prosthesis_core.params import LegParams, TreadmillParams
from prosthesis_core.plant import PlantConfig, PlantSimulator
from rig_emulator.emulator import Impairment, command_age_on_rig_time_ns
from rig_emulator.peer import LinkPeer, hold_posture
from rig_emulator.process import REPO, EmulatorProcess

pytestmark = pytest.mark.processes  # starts the stack's processes (make test-fast skips it)


def test_emulator_applies_the_newest_command_and_echoes_it(tmp_path):
    stats = tmp_path / "stats.json"
    with EmulatorProcess("--stats", str(stats)) as rig:
        c = LinkPeer(rig)
        session = c.connect()
        states = c.states(0.5, answer=hold_posture)
        c.close()
    assert session.held and session.rig_run == rig.run_id
    assert len(states) > 100
    steps = [s.step for s in states]
    assert steps == sorted(steps) and len(set(steps)) == len(steps)
    assert all(s.session == session.session for s in states)
    assert states[0].faults & P.RIG_HELD  # on its stand until the first real command
    answered = [s for s in states if s.cmd_seq and not s.faults & P.RIG_HELD]
    assert len(answered) > 100 and not any(s.faults & P.FAULT_END_STOP for s in states)
    assert all(s.effort == c.sent[s.cmd_seq] for s in answered)  # the effort applied is echoed
    assert any(s.cmd_latency_ns != P.LATENCY_UNKNOWN for s in answered)
    summary = json.loads(stats.read_text())
    assert summary["sessions"] == 1 and summary["run"] == rig.run_id and not summary["commands_rejected"]
    assert summary["latency_ns"]["count"] > 50
    peak = np.max(np.abs([c.sent[s.cmd_seq] for s in answered]), axis=0)
    assert np.all(np.array(summary["max_abs_effort"]) >= peak)


def test_the_record_names_the_state_each_applied_command_answered(tmp_path):
    rec = tmp_path / "rec.npz"
    with EmulatorProcess("--record", str(rec)) as rig:
        c = LinkPeer(rig)
        c.connect()
        c.states(0.5, answer=hold_posture)
        c.close()
    log = np.load(rec)
    answering = log["cmd_seq"] > 0
    answers = log["cmd_answers_step"]
    assert np.count_nonzero(answers >= 0) > 100
    # Each applied command's answered state, as the client sent it; the hand-shake's safe
    # commands and the ticks with none applied answer nothing (-1).
    sent = [c.answered.get(int(q), -1) for q in log["cmd_seq"][answering]]
    assert [int(a) for a in answers[answering]] == sent
    assert np.all(answers[~answering] == -1)
    assert np.all(answers[answers >= 0] < log["step"][answers >= 0])  # a state before the tick applying it


def test_emulator_watchdog_zeroes_effort_and_resumes_on_fresh_command(tmp_path):
    rec = tmp_path / "rec.npz"
    with EmulatorProcess("--watchdog-ms", "10", "--record", str(rec)) as rig:
        c = LinkPeer(rig)
        c.connect()
        driven = []  # 150 states with a command applied, however long a loaded machine takes

        def driven_150(state) -> bool:
            if state.cmd_seq and not state.faults & (P.RIG_HELD | P.FAULT_WATCHDOG):
                driven.append(state)
            return len(driven) >= 150

        c.until(driven_150, answer=hold_posture)
        # Silent until the rig has said for 30 states that its watchdog holds (however late the
        # states come in) ...
        tripped = []

        def thirty_tripped(state) -> bool:
            if state.faults & P.FAULT_WATCHDOG:
                tripped.append(state)
            return len(tripped) >= 30

        quiet = c.until(thirty_tripped)
        # ... then answering again until a state shows a fresh command applied.
        resumed = c.until(lambda s: s.cmd_seq == c.link.command_seq and not s.faults & P.FAULT_WATCHDOG,
                          answer=hold_posture)
        c.close()
    assert quiet[-1].effort == (0.0, 0.0, 0.0) and quiet[-1].cmd_seq == 0
    last = resumed[-1]
    assert last.effort == c.sent[last.cmd_seq]
    log = np.load(rec)
    rx = log["cmd_rx_ns"]
    # The rig's own record: once its watchdog time (+ one period) has passed since the newest
    # command it received, on the rig's time (its own stalls frozen), the effort is exactly
    # zero; before that, the command's.
    expired = command_age_on_rig_time_ns(log) > 11_000_000
    assert expired.sum() >= 25 and np.all(log["effort"][expired] == 0.0)
    assert np.all(log["faults"][expired] & P.FAULT_WATCHDOG)
    fresh = (rx > 0) & ((log["faults"] & (P.RIG_HELD | P.FAULT_END_STOP)) == 0)
    assert fresh.sum() > 100 and np.all(np.any(log["effort"][fresh] != 0.0, axis=1))


STALL_S = 0.25  # the emulator's own stall, injected: SIGSTOP, then SIGCONT this much later
STALL_WATCHDOG_MS = 80  # shorter than the stall, longer than the test's own answer


def stalled_run(tmp_path, policy: str):
    """Drive the leg with the posture hold, stop the emulator process (SIGSTOP) for STALL_S
    right after it applied the newest command, the test silent meanwhile (as the whole
    machine would be), then drive on, answering only the states sent after the stall (so
    no command reaches the rig before its first tick after it). Returns the states
    received, the rig's record, its stats and the index of the first state after the stall."""
    rec, stats = tmp_path / "rec.npz", tmp_path / "stats.json"
    with EmulatorProcess("--on-own-stall", policy, "--watchdog-ms", str(STALL_WATCHDOG_MS),
                         "--record", str(rec), "--stats", str(stats)) as rig:
        c = LinkPeer(rig)
        c.connect()
        states = c.states(0.2, answer=hold_posture)
        states += c.until(lambda s: s.cmd_seq == c.link.command_seq and not s.faults & P.RIG_HELD,
                          answer=hold_posture)
        lost_before = c.link.lost
        os.kill(rig.proc.pid, signal.SIGSTOP)
        time.sleep(STALL_S)
        resumed_ns = time.monotonic_ns()  # the rig's clock is this one: a state after it is new
        os.kill(rig.proc.pid, signal.SIGCONT)
        states += c.states(0.2, answer=lambda s: hold_posture(s) if s.rig_time_ns > resumed_ns else None)
        lost = c.link.lost - lost_before
        c.close()
    gaps = np.diff([s.rig_time_ns for s in states])
    after = int(np.argmax(gaps)) + 1
    assert gaps[after - 1] >= 0.9 * STALL_S * 1e9  # the stall, seen on the rig's clock
    assert lost == 0, f"{lost} states lost on loopback"
    return states, dict(np.load(rec)), json.loads(stats.read_text()), after


def integrated(x, effort, periods: int) -> np.ndarray:
    """The emulator's plant (default leg, 1 kHz, 4 RK4 sub-steps) from state x, ``periods``
    periods with ``effort``."""
    plant = PlantSimulator(LegParams(), TreadmillParams(), PlantConfig(1000.0, 4), np.array(x))
    for _ in range(periods):
        plant.step(np.array(effort))
    return plant.state


def test_own_stall_frozen_the_leg_continues_from_before_it(tmp_path):
    states, log, stats, after = stalled_run(tmp_path, "freeze")
    before, first = states[after - 1], states[after]
    # Neither lost packets nor missed rig periods: the next state, one step on ...
    assert first.seq == before.seq + 1 and first.step == before.step + 1
    assert first.faults & P.FAULT_OVERRUN and not first.faults & (P.FAULT_END_STOP | P.RIG_HELD)
    # ... one period's integration from the state before the stall, with the command in force:
    # the watchdog did not trip for the stalled time.
    assert not first.faults & P.FAULT_WATCHDOG and first.cmd_seq == before.cmd_seq
    np.testing.assert_allclose(integrated(before.q + before.dq, first.effort, 1), first.q + first.dq,
                               rtol=0, atol=1e-12)
    assert stats["on_own_stall"] == "freeze" and stats["rig_stalls"] >= 1
    assert stats["rig_stall_periods"] >= 0.9 * STALL_S * 1000
    # The record: the stalled time frozen, the command's age on the rig's time within the watchdog.
    i = int(np.flatnonzero(log["step"] == first.step)[0])
    assert log["frozen_ns"][i] - log["frozen_ns"][i - 1] >= 0.9 * STALL_S * 1e9
    assert command_age_on_rig_time_ns(log)[i] <= STALL_WATCHDOG_MS * 1e6
    assert stats["steps"] == stats["ticks"]  # every step a tick: none caught up


def test_own_stall_caught_up_is_integrated_through(tmp_path):
    states, log, stats, after = stalled_run(tmp_path, "catch-up")
    before, first = states[after - 1], states[after]
    periods = first.step - before.step  # the stalled periods and the period after them
    assert first.seq == before.seq + 1 and periods >= 0.9 * STALL_S * 1000
    assert first.faults & P.FAULT_OVERRUN and not first.faults & (P.FAULT_END_STOP | P.RIG_HELD)
    # The watchdog on the wall clock: the command is older than its time, the effort zero ...
    assert first.faults & P.FAULT_WATCHDOG and first.cmd_seq == 0 and first.effort == (0.0, 0.0, 0.0)
    i = int(np.flatnonzero(log["step"] == first.step)[0])
    assert log["frozen_ns"][i] == 0 and command_age_on_rig_time_ns(log)[i] > STALL_S * 1e9
    # ... and every stalled period integrated with it.
    np.testing.assert_allclose(integrated(before.q + before.dq, first.effort, periods), first.q + first.dq,
                               rtol=0, atol=1e-12)
    assert stats["on_own_stall"] == "catch-up" and stats["rig_stalls"] >= 1
    assert stats["rig_stall_periods"] >= periods - 1
    assert stats["steps"] == stats["ticks"] + stats["rig_stall_periods"]


def stopped(pid: int) -> bool:
    with open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()[0] == "T"


def test_the_round_trip_ends_at_the_commands_arrival_not_at_the_rig_reading_it(tmp_path):
    """A command that waits in the socket while the emulator itself is stopped: the round
    trip it reports is the wire's (state sent → command queued by the kernel), and the wait
    is the emulator's own (``own_read_ns``)."""
    stats = tmp_path / "stats.json"
    with EmulatorProcess("--stats", str(stats)) as rig:
        c = LinkPeer(rig)
        c.connect()
        c.states(0.1, answer=hold_posture)
        state = c.until(lambda s: not s.faults & P.RIG_HELD)[-1]  # the newest state, unanswered
        os.kill(rig.proc.pid, signal.SIGSTOP)
        while not stopped(rig.proc.pid):
            time.sleep(0.001)
        c.send(hold_posture(state))
        queued_ns = time.monotonic_ns()  # the kernel queued it within sendto (loopback)
        marker = c.link.command_seq
        time.sleep(0.2)
        resumed_ns = time.monotonic_ns()
        os.kill(rig.proc.pid, signal.SIGCONT)
        answered = c.until(lambda s: s.cmd_seq == marker, answer=hold_posture)[-1]
        c.close()
    summary = json.loads(stats.read_text())
    slack_ns = 100_000  # the stamp's shift from the wall clock to the monotonic one, µs at most
    # The state was sent after its tick: the round trip is at most queued − tick ...
    assert 0 <= answered.cmd_latency_ns <= queued_ns - state.rig_time_ns + slack_ns
    # ... though the emulator read the command only after it resumed: its own wait.
    assert summary["own_read_ns"]["max"] >= resumed_ns - queued_ns - slack_ns
    assert summary["own_send_ns"]["count"] > 100 and summary["own_send_ns"]["p50"] > 0


def test_emulator_rejects_bad_and_old_packets_and_never_applies_them(tmp_path):
    stats = tmp_path / "stats.json"
    rng = np.random.default_rng(3)
    with EmulatorProcess("--stats", str(stats)) as rig:
        c = LinkPeer(rig)
        c.connect()
        c.send((1.0, 1.0, 1.0))
        old = c.link.command((1e6, 1e6, 1e6), safe=False, stamp_ns=0)  # sent below, after a newer one
        c.send((1.0, 1.0, 1.0))
        c.states(0.05)
        # In the session, with a valid tag: NaN effort, a state packet; an old sequence number;
        # random bytes.
        mac, session = c.link._mac, c.link.session
        head = P.HEADER.pack(P.MAGIC, P.VERSION, P.KIND_COMMAND, P.COMMAND_SIZE, session, 1000)
        c.sock.sendto(mac.seal(head + P.COMMAND_BODY.pack(0, 0, math.nan, 0.0, 0.0, 0)), c.addr)
        state = P.StatePacket(session, 1001, 1, 0, (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0))
        c.sock.sendto(P.encode_state(state, mac), c.addr)
        c.sock.sendto(old, c.addr)
        for _ in range(200):
            c.sock.sendto(rng.integers(0, 256, int(rng.integers(1, 120)), dtype=np.uint8).tobytes(), c.addr)
        # The emulator reads its socket in order: once a state says it applied a command sent
        # after all of the above, every one of them has been judged.
        c.send((1.0, 1.0, 1.0))
        marker = c.link.command_seq
        states = c.until(lambda s: s.cmd_seq >= marker, answer=lambda s: (1.0, 1.0, 1.0))
        c.close()
    summary = json.loads(stats.read_text())
    rejected = summary["commands_rejected"]
    assert sum(rejected.values()) == 203, rejected
    assert rejected["non_finite"] == 1 and rejected["wrong_kind"] == 1 and rejected["late"] == 1
    assert summary["max_abs_effort"] == [1.0, 1.0, 1.0]
    assert any(s.faults & P.FAULT_BAD_PACKET for s in states)


def test_emulator_loss_and_delay_are_seeded_and_take_effect():
    with EmulatorProcess("--loss", "0.3", "--delay-ms", "3", "--seed", "1") as rig:
        c = LinkPeer(rig)
        c.connect()  # hellos and welcomes are lost too: retried
        states = c.states(1.0, answer=lambda s: (1.0, 0.0, 0.0))
        c.close()
    # Each state's fate follows from the seed and its sequence number: the states received
    # are exactly those the seeded decision keeps, whatever periods the emulator missed.
    seqs = [s.seq for s in states]
    assert seqs == sorted(seqs) and len(seqs) > 200
    out = Impairment(0.3, 0.003, 0.0, seed=1, stream=1)
    expected = [k for k in range(seqs[0], seqs[-1] + 1) if not out.drops(k)]
    assert seqs == expected
    received = len(seqs) / (seqs[-1] - seqs[0] + 1)
    assert 0.6 < received < 0.8  # 70 % expected
    latencies = [s.cmd_latency_ns for s in states if s.cmd_seq and s.cmd_latency_ns != P.LATENCY_UNKNOWN]
    assert latencies and min(latencies) >= 6_000_000  # 3 ms each way


def test_impairment_decisions_depend_on_seed_and_packet_only():
    a = Impairment(0.3, 0.0, 0.002, seed=7, stream=1)
    keys = range(1, 20_001)
    first = [a.due(0, k) for k in keys]
    assert [a.due(0, k) for k in reversed(keys)][::-1] == first  # order of asking does not matter
    kept = [d for d in first if d is not None]
    assert 0.29 < 1 - len(kept) / len(first) < 0.31
    assert min(kept) >= 0 and max(kept) < 2_000_000 and len(set(kept)) > 1000  # jitter spread
    other_seed = Impairment(0.3, 0.0, 0.002, seed=8, stream=1)
    other_stream = Impairment(0.3, 0.0, 0.002, seed=7, stream=0)
    assert [other_seed.due(0, k) for k in keys] != first
    assert [other_stream.due(0, k) for k in keys] != first


@pytest.mark.parametrize("args,message", [
    (["--port", "70000"], "port"), (["--port", "0", "--loss", "1.5"], "probability"),
    (["--port", "0", "--delay-ms", "-1"], ">= 0"), (["--port", "0", "--rate", "0"], "> 0"),
    (["--port", "0", "--x0", "sideways"], "x0"), (["--port", "0", "--peer", "nohost"], "HOST:PORT"),
    (["--port", "0", "--substeps", "0"], ">= 1"), ([], "--port"),
    (["--port", "0", "--on-own-stall", "thaw"], "--on-own-stall"),
    (["--port", "0", "--lose-start-commands", "-1"], "--lose-start-commands"),
    (["--port", "0", "--lose-start-commands", "two"], "--lose-start-commands"),
    (["--port", "0", "--on-own-stall"], "--on-own-stall"),
    (["--port", "0", "--host", "0.0.0.0"], "no rig key"),  # every interface, without a key
    (["--port", "0", "--key-file", "/no/such/rig.key"], "No such file"),
])
def test_bad_flags_exit_2_with_a_message(args, message):
    env = {k: v for k, v in os.environ.items() if k not in (KEY_FILE_ENV, KEY_ENV)}
    r = subprocess.run([sys.executable, "-m", "rig_emulator", *args], cwd=REPO, env=env, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "error" in r.stderr and message in r.stderr, r.stderr
