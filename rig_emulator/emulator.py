"""A rig controller in software: the leg model in real time at 1 kHz behind the UDP protocol.

It stands in for the test robot's real-time target so the hardware bridge runs against
something real here, and it is the reference implementation of the rig's side of the
link (:class:`hardware_bridge.link.RigSideLink`): it takes a session only through the
handshake, only while the leg is held (or from the bridge it is bound to), applies
commands only from its bound session's peer and sends its states only to it. Each period
it integrates the plant (``prosthesis_core.plant``, Eq. 1 with RK4) over the period that
just ended with the newest valid command, then sends the state of the new sample to the
peer. Like the sim's realtime mode, a command that arrives within a period is applied
over that whole period (the sub-period latency is not modelled); a later one is applied
from the next period on.

The command round trip it reports (``cmd_latency_ns`` in each state, ``latency_ns`` in its
stats) is the wire's, as a rig's real-time target sees it: from the state handed to the
socket to the kernel's arrival stamp of the command answering it. Its own part of each
period lies outside it and is reported beside it: the tick to the state handed out
(integrating, sealing: ``own_send_ns``) and a datagram's arrival to its read (its wake-up:
``own_read_ns``). A datagram's arrival stamp is also its time for the impairments below and
for the watchdog.

Until the first command that is not flagged SAFE arrives, the leg is held on its stand
at x0 (states are sent, flagged RIG_HELD, the plant is not integrated): a trial starts
from x0 whenever the bridge starts, as the lockstep sim does. A bridge that closes its
session (COMMAND_CLOSE) puts the leg back on its stand where it is, at rest.

The emulated leg has end stops (``END_STOPS``: q1 within ±0.5 m, the offline loop's
divergence bound; thigh and knee within a physical range): a state beyond them, or a
non-finite one, is caught at the last good state, at rest, flagged FAULT_END_STOP, and
stays there until the emulator is restarted. The bridge's default position limits are tighter.

Its own watchdog applies zero effort when no valid command arrived for ``watchdog_s``
and resumes on the next fresh command.

Its period is the stack's one fixed-rate loop (:class:`stack_common.fixed_rate.FixedRateLoop`,
sleeping in ``select()`` on its socket). When the emulator itself wakes a period or more
late (its own stall: the machine it runs on stalled, not the stack), ``on_own_stall``
decides, since a real rig's controller would not have stalled with it:

* ``freeze`` (default): the leg is not integrated through the stalled time. The missed
  deadlines are skipped (the loop keeps its phase on the wall clock) and the rig's time
  stands still: ``step`` counts the periods the leg was integrated, so the next state is
  the next step, one period on from the state before the stall. The bridge sees no gap
  in ``step`` (no missed rig periods) and none in ``seq`` (no lost packets); it sees the
  state come late, flagged FAULT_OVERRUN. The watchdog measures a command's age on the
  rig's time too: a stalled process could not have received commands, so the stalled
  time does not count towards it.
* ``catch-up``: the stalled periods are integrated at once with the effort in force (rig
  time stays wall time), ``step`` jumps by them (the bridge counts them as missed rig
  periods), the state is flagged FAULT_OVERRUN and the watchdog runs on the wall clock.

Either way each stall is counted (``rig_stalls``) with the periods it covered
(``rig_stall_periods``); a late or missing command while the emulator is on time trips
its watchdog the same under both.

Fault injection, seeded: each datagram in either direction is dropped with probability
``loss`` and held ``delay_s`` (+ uniform ``jitter_s``) before it is sent or handled. Whether
a packet is dropped, and its jitter, follow from the seed and the packet's sequence number
alone, so a seed drops the same packets however the run's timing falls. And
deterministic: ``lose_start_commands`` N drops the first N commands that would take the leg
off its stand (not flagged SAFE), as they come in (a start-up whose answer is lost).
"""

from __future__ import annotations

import heapq
import json
import math
import os
import select
import socket
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from hardware_bridge import protocol
from hardware_bridge.held_io import ArrivalStamps
from hardware_bridge.link import RigSideLink, resolve_key
from prosthesis_core.closed_loop import ClosedLoopSettings
from prosthesis_core.gait import load_gait
from prosthesis_core.params import LegParams, TreadmillParams
from prosthesis_core.plant import PlantConfig, PlantSimulator, last_sample_time
from stack_common.diagnostics import LatencyStats
from stack_common.fixed_rate import SKIP, FixedRateLoop

END_STOPS = ((-0.5, 0.5), (0.0, 3.1), (-0.5, 2.8))  # m, rad, rad: hip, thigh, knee travel
MAX_DRAIN_PER_WAKE = 256  # datagrams handled per wake-up, so a flood cannot starve the tick
LATENCY_RING = 4096  # state send times kept to measure command round trips
ON_OWN_STALL = ("freeze", "catch-up")  # what a stall of the emulator's own loop does (module doc)


@dataclass(frozen=True)
class EmulatorConfig:
    """How the emulated rig runs; times in seconds, ``duration_s`` 0 means until stopped."""

    port: int
    host: str = "127.0.0.1"
    peer: tuple[str, int] | None = None
    rate_hz: float = 1000.0
    substeps: int = 4
    watchdog_s: float = 0.010
    scale: float = 1.0
    x0: str = "desired"
    gait: str | None = None
    gait_period_s: float | None = None  # loop ``gait`` at this period (whole strides)
    trial_duration_s: float | None = None  # the trial the gait must cover (None: duration_s)
    loss: float = 0.0
    delay_s: float = 0.0
    jitter_s: float = 0.0
    seed: int = 0
    duration_s: float = 0.0
    record: str | None = None
    stats: str | None = None
    key_file: str | None = None  # else $PROSTHESIS_RIG_KEY_FILE / $PROSTHESIS_RIG_KEY (hardware_bridge.link)
    on_own_stall: str = "freeze"  # one of ON_OWN_STALL
    lose_start_commands: int = 0  # the first N commands that would take the leg off its stand

    def __post_init__(self) -> None:
        if not (isinstance(self.port, int) and 0 <= self.port < 65536):
            raise ValueError(f"port must be 0..65535, got {self.port!r}")
        if not 0.0 <= self.loss < 1.0:
            raise ValueError(f"loss must be a probability in [0, 1), got {self.loss!r}")
        for name in ("delay_s", "jitter_s", "duration_s", "trial_duration_s"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
        if not (math.isfinite(self.watchdog_s) and self.watchdog_s > 0):
            raise ValueError(f"watchdog_s must be > 0, got {self.watchdog_s!r}")
        if not (isinstance(self.lose_start_commands, int) and self.lose_start_commands >= 0):
            raise ValueError(f"lose_start_commands must be an integer >= 0, got {self.lose_start_commands!r}")
        if self.on_own_stall not in ON_OWN_STALL:
            raise ValueError(f"on_own_stall must be one of {', '.join(ON_OWN_STALL)}, "
                             f"got {self.on_own_stall!r}")
        # Validates rate, sub-steps, scale and x0 with the core's own rules.
        ClosedLoopSettings(rate_hz=self.rate_hz, substeps=self.substeps, scale=self.scale, x0=self.x0)


@dataclass
class EmulatorStats:
    """Counters written as JSON at exit (``--stats``)."""

    steps: int = 0
    plant_steps: int = 0
    ticks: int = 0
    on_own_stall: str = ""
    rig_stalls: int = 0  # the emulator's own loop woke a period or more late (events)
    rig_stall_periods: int = 0  # the deadlines those stalls covered (frozen or caught up)
    states_sent: int = 0
    replies_sent: int = 0
    datagrams_received: int = 0
    commands_applied: int = 0
    commands_rejected: dict = field(default_factory=dict)  # by reason (hardware_bridge.link)
    sessions: int = 0
    closes: int = 0
    handshakes_refused: dict = field(default_factory=dict)  # by reason: busy, not_peer
    auth: str = ""
    watchdog_trips: int = 0
    end_stops: int = 0
    watchdog_periods: int = 0
    dropped_in: int = 0
    dropped_out: int = 0
    start_commands_lost: int = 0  # lose_start_commands: dropped so far
    max_abs_effort: list = field(default_factory=lambda: [0.0, 0.0, 0.0])
    # count, p50, p99, max (ns, 1 µs bins) of the command round trip: a state handed to the
    # socket → the kernel's arrival stamp of the command answering it (the wire's round trip,
    # as a rig's real-time target sees it), and of the emulator's own part of each period
    # outside it: tick → the state handed out (integrating, sealing), a datagram's arrival →
    # the emulator reading it (its wake-up).
    latency_ns: dict = field(default_factory=dict)
    own_send_ns: dict = field(default_factory=dict)
    own_read_ns: dict = field(default_factory=dict)
    run: int = 0  # the rig's run id (a new one at every start)


_MASK64 = (1 << 64) - 1


def _unit_interval(seed: int, stream: int, key: int) -> float:
    """A uniform number in [0, 1) that depends only on (seed, stream, key): SplitMix64's
    finaliser over the three, so a packet's fate follows from its sequence number, not
    from how many packets (or missed periods) came before it."""
    z = (seed * 0x9E3779B97F4A7C15 + stream * 0xBF58476D1CE4E5B9 + key * 0x94D049BB133111EB) & _MASK64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK64
    return ((z ^ (z >> 31)) >> 11) / float(1 << 53)


class Impairment:
    """Seeded loss and delay for one direction (``stream``: 0 in, 1 out), decided per packet
    from its sequence number ``key``: the same seed drops the same packets whatever the
    timing of the run."""

    def __init__(self, loss: float, delay_s: float, jitter_s: float, seed: int, stream: int) -> None:
        self.loss, self.seed, self.stream = loss, seed, stream
        self.delay_ns, self.jitter_ns = int(delay_s * 1e9), int(jitter_s * 1e9)

    @property
    def active(self) -> bool:
        return self.loss > 0 or self.delay_ns > 0 or self.jitter_ns > 0

    def drops(self, key: int) -> bool:
        return self.loss > 0 and _unit_interval(self.seed, 2 * self.stream, key) < self.loss

    def due(self, now_ns: int, key: int) -> int | None:
        """When to deliver packet ``key`` seen now, or None to drop it."""
        if self.drops(key):
            return None
        if not self.jitter_ns:
            return now_ns + self.delay_ns
        jitter = _unit_interval(self.seed, 2 * self.stream + 1, key)
        return now_ns + self.delay_ns + int(jitter * self.jitter_ns)


def command_age_on_rig_time_ns(record) -> np.ndarray:
    """From a ``--record`` file's columns: for each sample, how long before it the newest
    command the rig had applied arrived, less the time the rig froze since (its own stalls
    under ``freeze``; none under ``catch-up``), i.e. the age its watchdog judges.

    A command received between samples j-1 and j arrived when the frozen time was that of
    sample j-1 (a stall is frozen at the tick that ends it). 0 before any command."""
    t, rx, frozen = record["rig_time_ns"], record["cmd_rx_ns"], record["frozen_ns"]
    before = np.clip(np.searchsorted(t, rx, side="right") - 1, 0, None)
    newest = np.maximum.accumulate(np.where(rx > 0, rx - frozen[before], 0))
    return np.where(newest > 0, (t - frozen) - newest, 0)


def _takes_off_stand(data: bytes) -> bool:
    """Whether a datagram reads as a command not flagged SAFE (its tag unchecked: what to drop only)."""
    try:
        header = protocol.parse_header(data)
    except protocol.PacketError:
        return False
    return header.kind == protocol.KIND_COMMAND and not (
        protocol.COMMAND_BODY.unpack_from(data, protocol.HEADER.size)[-1] & protocol.COMMAND_SAFE)


class RigEmulator:
    """The emulated rig; ``run()`` blocks until the duration ends or ``stop()`` is called."""

    def __init__(self, config: EmulatorConfig) -> None:
        self.config = config
        trial_s = config.duration_s if config.trial_duration_s is None else config.trial_duration_s
        self.gait = gait = load_gait(config.gait, period_s=config.gait_period_s,
                                     last_sample_s=last_sample_time(trial_s, config.rate_hz))
        settings = ClosedLoopSettings(rate_hz=config.rate_hz, substeps=config.substeps,
                                      scale=config.scale, x0=config.x0)
        self.plant = PlantSimulator(LegParams().scaled(config.scale), TreadmillParams(),
                                    PlantConfig(config.rate_hz, config.substeps),
                                    settings.initial_state(gait))
        PlantSimulator(self.plant.leg, self.plant.treadmill, self.plant.config,
                       self.plant.state).step(np.zeros(3))  # compile/load the kernels before t0
        self.period_ns = int(round(1e9 / config.rate_hz))
        self._in = Impairment(config.loss, config.delay_s, config.jitter_s, config.seed, stream=0)
        self._out = Impairment(config.loss, config.delay_s, config.jitter_s, config.seed, stream=1)
        self._unparsed_in = 0  # key of inbound datagrams without a readable sequence number
        # The run id tells the bridge that the rig restarted and the nonces make each session
        # new: they must differ across restarts even with the same seed, so they come from
        # os.urandom, not from the seeded stream.
        key = resolve_key(config.key_file, os.environ, config.host)
        self.link = RigSideLink(key, watchdog_s=config.watchdog_s, peer=config.peer)
        self.run_id = self.link.run_id
        self.stats = EmulatorStats(run=self.run_id, auth=key.describe(), on_own_stall=config.on_own_stall)
        self._freeze = config.on_own_stall == "freeze"
        self._frozen_ns = 0  # stalled time the leg was not integrated through (freeze)
        self._cmd_frozen_ns = 0  # _frozen_ns when the newest command arrived
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.sock.bind((config.host, config.port))
        self.port = self.sock.getsockname()[1]
        self._arrivals = ArrivalStamps(self.sock)
        self._arrivals.start()
        self._stop = False
        self._queue: list = []  # (due_ns, n, direction, payload, addr)
        self._n = 0
        self._rejected_seen = 0
        self._last_cmd_seq = 0
        self._effort = np.zeros(3)
        self._cmd_seq_applied = 0
        self._cmd_rx_ns: int | None = None
        self._cmd_latency_ns = protocol.LATENCY_UNKNOWN
        self._sent_ns = np.zeros(LATENCY_RING, dtype=np.int64)
        self._sent_seq = np.zeros(LATENCY_RING, dtype=np.int64)
        self._sent_step = np.zeros(LATENCY_RING, dtype=np.int64)  # the step of each state sent
        self._latencies = LatencyStats()  # a histogram: the same memory however long the run
        self._own_send = LatencyStats()
        self._own_read = LatencyStats()
        self._bad_since_state = False
        self._tripped = False
        self._held = True
        self._end_stop = False
        self._stops_lo = np.array([lo for lo, _ in END_STOPS])
        self._stops_hi = np.array([hi for _, hi in END_STOPS])
        self._step = 0  # rig time in periods (the states' step): one per tick, + the caught-up ones
        self._log: dict[str, list] = {"step": [], "rig_time_ns": [], "effort": [], "x": [], "cmd_seq": [],
                                      "cmd_answers_step": [], "cmd_rx_ns": [], "faults": [], "frozen_ns": []}
        self._cmd_answers_step = -1  # the step of the state the newest command answered (-1: none known)

    def stop(self) -> None:
        self._stop = True

    # --- receiving ------------------------------------------------------------------------
    def _handle(self, data: bytes, addr, now_ns: int) -> None:
        self.stats.datagrams_received += 1
        packet, reply = self.link.receive(data, addr, now_ns * 1e-9, held=self._held)
        if reply is not None:
            self._send_out(reply, addr, now_ns, key=protocol.HEADER.unpack_from(reply)[5], state=False)
        rejected = sum(self.link.rejected.values())
        if rejected != self._rejected_seen:
            self._rejected_seen = rejected
            self._bad_since_state = True
        if packet is None:
            return
        self._last_cmd_seq = packet.seq
        self._effort = np.array(packet.effort)
        self._cmd_rx_ns = now_ns
        self._cmd_frozen_ns = self._frozen_ns
        if not packet.flags & protocol.COMMAND_SAFE:
            self._held = False
        self._tripped = False
        slot = packet.answers_seq % LATENCY_RING
        safe = packet.flags & protocol.COMMAND_SAFE  # hellos and safe holds answer nothing
        self._cmd_answers_step = -1
        if not safe and packet.answers_seq and self._sent_seq[slot] == packet.answers_seq:
            round_trip_ns = max(0, now_ns - int(self._sent_ns[slot]))
            self._cmd_latency_ns = min(round_trip_ns, protocol.LATENCY_UNKNOWN - 1)
            self._latencies.add(self._cmd_latency_ns * 1e-9)
            self._cmd_answers_step = int(self._sent_step[slot])
        if packet.flags & protocol.COMMAND_CLOSE:
            self._put_on_stand()

    def _put_on_stand(self) -> None:
        """The session ended: the leg is caught where it is, at rest, until the next session."""
        self._held = True
        self._cmd_rx_ns = None
        self._tripped = False
        if not self._end_stop:
            x = self.plant.state.copy()
            x[3:] = 0.0
            steps = self.plant.steps
            self.plant.reset(x)
            self.plant.steps = steps

    def _receive(self) -> None:
        for _ in range(MAX_DRAIN_PER_WAKE):
            try:
                data, addr = self.sock.recvfrom(2048)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ICMP port unreachable surfaced on Linux; not fatal
                continue
            # Each datagram's own time, its arrival: the kernel's stamp (a stamp not yet on,
            # or one the clocks' offset put after the read, is the read's time).
            read_ns = time.monotonic_ns()
            stamp = self._arrivals.last_ns()
            now_ns = stamp if 0 < stamp <= read_ns else read_ns
            self._own_read.add((read_ns - now_ns) * 1e-9)
            if (self.stats.start_commands_lost < self.config.lose_start_commands and self._held
                    and _takes_off_stand(data)):
                self.stats.start_commands_lost += 1
                continue
            if self._in.active:
                due = self._in.due(now_ns, self._inbound_key(data))
                if due is None:
                    self.stats.dropped_in += 1
                else:
                    self._push(due, "in", data, addr)
            else:
                self._handle(data, addr, now_ns)

    def _inbound_key(self, data: bytes) -> int:
        """A datagram's sequence number; others (garbage) get keys of their own above 2^32."""
        if len(data) >= protocol.HEADER.size and data[:4] == protocol.MAGIC:
            return protocol.HEADER.unpack_from(data)[5]
        self._unparsed_in += 1
        return protocol.SEQ_MODULO + self._unparsed_in

    def _push(self, due: int, direction: str, data: bytes, addr) -> None:
        self._n += 1
        heapq.heappush(self._queue, (due, self._n, direction, data, addr))

    def _release(self, now_ns: int) -> None:
        while self._queue and self._queue[0][0] <= now_ns:
            _, _, direction, data, addr = heapq.heappop(self._queue)
            if direction == "in":
                self._handle(data, addr, now_ns)
            else:
                self._sendto(data, addr, direction == "out")

    def _sendto(self, data: bytes, addr, state: bool = True) -> None:
        try:
            self.sock.sendto(data, addr)
        except OSError:
            return  # a peer that went away; the watchdog covers it
        if state:
            self.stats.states_sent += 1
        else:
            self.stats.replies_sent += 1

    def _send_out(self, data: bytes, addr, now_ns: int, *, key: int, state: bool) -> None:
        """Send now, or through the outbound impairment (``key``: the packet's sequence number)."""
        if not self._out.active:
            self._sendto(data, addr, state)
            return
        due = self._out.due(now_ns, key)
        if due is None:
            self.stats.dropped_out += 1
        else:
            self._push(due, "out" if state else "reply", data, addr)

    # --- the period -----------------------------------------------------------------------
    def _command_age_ns(self, now_ns: int) -> int:
        """How long ago the newest command arrived, on the rig's time (stalled time frozen)."""
        return now_ns - self._cmd_rx_ns - (self._frozen_ns - self._cmd_frozen_ns)

    def _tick(self, now_ns: int, stalled: int) -> None:
        """Integrate the period that just ended with the effort in force (and, under catch-up,
        the ``stalled`` periods the loop missed before it), then send the new state."""
        faults = 0
        periods = 1
        if stalled:
            faults |= protocol.FAULT_OVERRUN
            if self._freeze:
                self._frozen_ns += stalled * self.period_ns
            else:
                periods += stalled
        if self._cmd_rx_ns is None or self._command_age_ns(now_ns) > self.config.watchdog_s * 1e9:
            if self._cmd_rx_ns is not None and not self._tripped:
                self.stats.watchdog_trips += 1
            self._tripped = self._cmd_rx_ns is not None
            effort = np.zeros(3)
            faults |= protocol.FAULT_WATCHDOG
            self.stats.watchdog_periods += periods
            applied_seq = 0
        else:
            effort = self._effort
            applied_seq = self._last_cmd_seq
        if self._bad_since_state:
            faults |= protocol.FAULT_BAD_PACKET
            self._bad_since_state = False
        self._step += periods
        if self._held or self._end_stop:
            faults |= protocol.RIG_HELD if self._held else protocol.FAULT_END_STOP
            effort = np.zeros(3)
            applied_seq = 0
        else:
            for _ in range(periods):
                last_good = self.plant.state.copy()
                self.plant.step(effort)
                x = self.plant.state
                if not (np.all(np.isfinite(x)) and np.all(x[:3] >= self._stops_lo)
                        and np.all(x[:3] <= self._stops_hi)):
                    self._end_stop = True
                    self.stats.end_stops += 1
                    last_good[3:] = 0.0
                    steps = self.plant.steps
                    self.plant.reset(last_good)  # also recomputes the GRF for the caught state
                    self.plant.steps = steps
                    faults |= protocol.FAULT_END_STOP
                    effort = np.zeros(3)
                    applied_seq = 0
                    break
        self.stats.steps = self._step
        self.stats.plant_steps = self.plant.steps
        self.stats.ticks += 1
        if applied_seq:
            self.stats.commands_applied += 1
        for j in range(3):
            self.stats.max_abs_effort[j] = max(self.stats.max_abs_effort[j], abs(float(effort[j])))
        self._send_state(now_ns, effort, faults, applied_seq)

    def _send_state(self, now_ns: int, effort, faults: int, applied_seq: int) -> None:
        x = self.plant.state
        packet = protocol.StatePacket(
            session=0, seq=0, step=self._step, rig_time_ns=now_ns,  # the link numbers it
            q=(float(x[0]), float(x[1]), float(x[2])), dq=(float(x[3]), float(x[4]), float(x[5])),
            effort=(float(effort[0]), float(effort[1]), float(effort[2])),
            grf=(float(self.plant.grf[0]), float(self.plant.grf[1])), faults=faults,
            cmd_seq=applied_seq,
            cmd_latency_ns=self._cmd_latency_ns if applied_seq else protocol.LATENCY_UNKNOWN)
        if self.config.record:
            log = self._log
            log["step"].append(self._step)
            log["rig_time_ns"].append(now_ns)
            log["effort"].append(packet.effort)
            log["x"].append(packet.q + packet.dq)
            log["cmd_seq"].append(applied_seq)
            log["cmd_answers_step"].append(self._cmd_answers_step if applied_seq else -1)
            log["cmd_rx_ns"].append(self._cmd_rx_ns if applied_seq and self._cmd_rx_ns else 0)
            log["faults"].append(faults)
            log["frozen_ns"].append(self._frozen_ns)
        sealed = self.link.seal_state(packet)
        if sealed is None:
            return  # no session: states go to nobody
        data, seq = sealed
        slot = seq % LATENCY_RING
        sent_ns = time.monotonic_ns()  # the round trip starts here, not at the tick (now_ns)
        self._own_send.add((sent_ns - now_ns) * 1e-9)
        self._sent_ns[slot] = sent_ns
        self._sent_seq[slot] = seq
        self._sent_step[slot] = self._step
        self._send_out(data, self.link.peer, sent_ns, key=seq, state=True)

    def _wait(self, seconds: float) -> None:
        """The loop's sleep: until the next deadline, a datagram, or the next held one is due."""
        now = time.monotonic_ns()
        self._release(now)
        if self._queue:
            seconds = min(seconds, max(0.0, (self._queue[0][0] - now) / 1e9))
        # select() sleeps with µs resolution; epoll and socket timeouts round up to 1 ms.
        if select.select((self.sock,), (), (), seconds)[0]:
            self._receive()

    def run(self) -> EmulatorStats:
        # SKIP: a tick after a stall serves the latest deadline and says how many went by;
        # _tick freezes them or integrates them (on_own_stall).
        loop = FixedRateLoop(self.config.rate_hz, SKIP, sleep=self._wait)
        try:
            start = loop.next().start_ns  # deadline 0: sample 0
            end = start + int(self.config.duration_s * 1e9) if self.config.duration_s > 0 else None
            self._send_state(start, np.zeros(3), protocol.RIG_HELD, 0)
            while not self._stop:
                tick = loop.next()
                self._release(tick.start_ns)
                self._tick(tick.start_ns, tick.skipped)
                self.stats.rig_stalls, self.stats.rig_stall_periods = loop.stalls, loop.missed_periods
                if end is not None and tick.start_ns >= end:
                    break
        finally:
            self._finish()
        return self.stats

    def _finish(self) -> None:
        self.sock.close()
        link = self.link.status()
        self.stats.commands_rejected = dict(self.link.rejected)
        self.stats.sessions, self.stats.closes = link["sessions"], link["closes"]
        self.stats.handshakes_refused = link["handshakes_refused"]
        for name, latencies in (("latency_ns", self._latencies), ("own_send_ns", self._own_send),
                                ("own_read_ns", self._own_read)):
            if len(latencies):
                us = latencies.percentiles_us()
                setattr(self.stats, name, {"count": len(latencies), "p50": us["p50_us"] * 1e3,
                                           "p99": us["p99_us"] * 1e3, "max": us["max_us"] * 1e3})
        if self.config.stats:
            Path(self.config.stats).write_text(json.dumps(asdict(self.stats), indent=1))
        if self.config.record:
            np.savez(self.config.record, **{k: np.array(v) for k, v in self._log.items()})
