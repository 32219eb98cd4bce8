"""hardware_bridge: the plant node for a real rig, behind the same contract as sim_node.

A thin skin: the rig's UDP state packets become /joint_states, /grf and /clock (stamped
with the rig's sample time t_k), and each /effort_controller/commands message goes
through the safety layer (:mod:`hardware_bridge.safety`) before it is sent to the rig.
The link to the rig (keys, handshake, authentication, sequence windows, counters) is
:class:`hardware_bridge.link.RigLink`; this node only moves its datagrams.

Time: a rig has wall time only, so the bridge is realtime only (no lockstep). It
publishes /clock = t_k of the rig sample, like sim_node in realtime mode, so the rest
of the stack runs unchanged with ``use_sim_time``; the bridge's own watchdog and timers
run on the steady clock. k counts rig periods since the bridge's first sample and keeps
counting across a rig restart, so stamps are strictly increasing; a lost packet or a
missed rig period is a gap in k, never a shifted sample. The trial's counters, clocks
and report keys are sim_node's (:class:`stack_common.plant_run.PlantRun`: the wall clock
starts with the answer to sample 0, whose latency is ``first_answer_ms``), the rig
link's and the safety layer's entries added to them.

Threads: a UDP thread receives states (select() with µs timeouts), publishes them and
enforces the watchdog at every rig period; the executor thread handles commands (sent
at once), the reset service and diagnostics. The safety layer is shared under a lock.

Composed with the controller in one process (``python -m control_loop --plant hardware``,
``composed=True``), the bridge subscribes to no command: its UDP thread is the real-time
loop (``control_loop.process.ComposedBridge``), which answers each rig state with the
controller's effort, puts it through the same safety layer and sends it to the rig, then
hands the sample and the answer to the observers' thread to publish. That thread owns
the link and the safety layer alone (no lock): its log lines and event reports go out
through the observers' thread, and a reset request from the service is handed to it.
"""

from __future__ import annotations

import contextlib
import math
import os
import select
import socket
import sys
import threading
import time
from collections import Counter

import numpy as np
from rclpy.node import Node
from rclpy.task import Future
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger

from prosthesis_core.bounds import RATE_HZ, TRIAL_DURATION_S, Bound, bound_of
from stack_common import contract as c
from stack_common.cli_args import print_report
from stack_common.conversions import (
    MessageRejected,
    command_from_cdr,
    controller_state_time_from_cdr,
    stamp_ns,
)
from stack_common.diagnostics import ERROR, WARN, LatencyStats, diagnostic_cdr
from stack_common.handover import NO_BEAT, LatestValue, in_pieces
from stack_common.parameters import (
    CLOCK_EVERY,
    FIFO_PRIORITY,
    WAIT_FOR_SUBSCRIBERS,
    WAIT_TIMEOUT_S,
    Spec,
    declare,
    integer_at_least,
    positive_number,
)
from stack_common.plant_endpoints import CLOCK_EVERY_DEFAULT, create_plant_publishers, sample_messages
from stack_common.plant_run import START, TIMED_OUT, PlantRun, PlantSample, StartGate
from stack_common.ros_time import matched, set_fifo_priority, steady_clock

from . import protocol
from .held_io import HeldGilSocket
from .link import Refusal, RigLink, Session, resolve_key, source_address
from .profile import ANSWERED, CHECKED, SENT, RigLoopProfile
from .realtime import tune_process
from .safety import EFFORT_MODES, WATCHDOG_MODES, SafeOutput, SafetyConfig, SafetyLayer

NODE_NAME = c.BRIDGE_NODE
_SAFETY = SafetyConfig()

_PORT = Bound(0, 65535, "", "a UDP port", integer=True)
_RO = {"read_only": True}  # the rig link and its safety limits are fixed while the bridge runs


def _safety_spec(name: str, description: str, **kw) -> Spec:
    default = getattr(_SAFETY, name)
    bound = bound_of(SafetyConfig, name) if isinstance(default, (tuple, float)) else None
    return Spec(f"safety.{name}", list(default) if isinstance(default, tuple) else default, description,
                bound, **kw, **_RO)


BRIDGE_SPECS = (
    Spec("rig_host", "127.0.0.1", "the rig controller's host name or address", **_RO),
    Spec("rig_port", 0, "the rig controller's UDP port (required)", _PORT, constraints="required: 1..65535",
         **_RO),
    # The path only, never the key (docs/hardware.md, Rig keys).
    Spec("rig_key_file", "", "the rig's key file (hex, mode 0600); empty: $PROSTHESIS_RIG_KEY_FILE, else "
         "$PROSTHESIS_RIG_KEY; required for a rig that is not on loopback", **_RO),
    Spec("local_port", 0, "the bridge's UDP port (0: any free port)", _PORT, **_RO),
    Spec("mode", "realtime", "the only mode: a rig has wall time", constraints="realtime (lockstep is "
         "refused: it exists only in simulation)", **_RO),
    Spec("rate_hz", c.DEFAULT_RATE_HZ, "the rig's period: stamps are t_k = k / rate_hz", RATE_HZ, **_RO),
    Spec("duration_s", 0.0, "trial length (0: run until stopped)",
         TRIAL_DURATION_S, **_RO),
    Spec("wait_for_subscribers", 1, "matched readers of /joint_states and /grf before sample 0",
         WAIT_FOR_SUBSCRIBERS, **_RO),
    Spec("wait_timeout_s", 30.0, "start-up: no controller, no rig session, or no answer to sample 0 the "
         "rig applied, this long ends the run (exit 1)", WAIT_TIMEOUT_S,
         **_RO),
    Spec("hello_period_s", 0.01, "hellos (and SAFE holds) this often while there is no session or the "
         "rig is silent", Bound(0.0, 1.0, "s", "a restarted rig is offered a session within this",
                                low_open=True), **_RO),
    Spec("latch_on_rig_restart", True, "a rig restart latches a fault (reset to resume)", **_RO),
    Spec("fifo_priority", 0, "> 0: the bridge SCHED_FIFO at this priority (as sim_node)", FIFO_PRIORITY,
         **_RO),
    Spec("clock_every", CLOCK_EVERY_DEFAULT, "/clock carries every n-th sample (as sim_node)", CLOCK_EVERY,
         **_RO),
    _safety_spec("effort_limit", "per joint |u| <= limit, hip_vertical, thigh, knee"),
    _safety_spec("effort_mode", "clamp: a command beyond the limit is clamped; reject: refused",
                 choices=EFFORT_MODES),
    _safety_spec("position_lower", "a joint below this latches a fault (zero effort until reset)"),
    _safety_spec("position_upper", "a joint above this latches a fault (zero effort until reset)"),
    _safety_spec("watchdog_s", "no valid command this long: the watchdog's safe effort"),
    _safety_spec("watchdog_mode", "the watchdog's safe effort: zero, or damping −D q̇",
                 choices=WATCHDOG_MODES),
    _safety_spec("damping", "D of the watchdog's damping hold"),
    _safety_spec("stale_state_s", "no rig state this long: the rig is silent (stale)"),
)
BRIDGE_DEFAULTS = {spec.name: spec.default for spec in BRIDGE_SPECS}


class BridgeConfig:
    """The validated bridge parameters (from the flat ROS mapping)."""

    def __init__(self, values: dict) -> None:
        host = values["rig_host"]
        if not isinstance(host, str) or not host:
            raise ValueError(f"rig_host must be a host name or address, got {host!r}")
        try:
            address = socket.gethostbyname(host)
            self.rig_addr = (address, _port("rig_port", values["rig_port"], allow_zero=False))
        except socket.gaierror as exc:
            raise ValueError(f"rig_host {host!r} does not resolve: {exc}") from None
        key_file = values["rig_key_file"]
        if not isinstance(key_file, str):
            raise ValueError(f"rig_key_file must be a path, got {key_file!r}")
        self.key = resolve_key(key_file or None, os.environ, self.rig_addr[0])
        if values["mode"] != "realtime":
            raise ValueError(f"mode {values['mode']!r}: the hardware bridge is realtime only "
                             "(a rig has wall time; lockstep exists only in simulation)")
        self.local_port = _port("local_port", values["local_port"], allow_zero=True)
        self.rate_hz = positive_number("rate_hz", values["rate_hz"])
        self.duration_s = float(values["duration_s"])
        if not (math.isfinite(self.duration_s) and self.duration_s >= 0):
            raise ValueError(f"duration_s must be >= 0 (0 = until stopped), got {values['duration_s']!r}")
        self.n_samples = int(round(self.duration_s * self.rate_hz)) if self.duration_s > 0 else None
        self.wait_for_subscribers = integer_at_least("wait_for_subscribers",
                                                     values["wait_for_subscribers"], 0)
        self.wait_timeout_s = positive_number("wait_timeout_s", values["wait_timeout_s"])
        self.hello_period_s = positive_number("hello_period_s", values["hello_period_s"])
        if not isinstance(values["latch_on_rig_restart"], bool):
            raise ValueError("latch_on_rig_restart must be true or false, "
                             f"got {values['latch_on_rig_restart']!r}")
        self.latch_on_rig_restart = values["latch_on_rig_restart"]
        prio = values["fifo_priority"]
        if isinstance(prio, bool) or not isinstance(prio, int) or not 0 <= prio <= 99:
            raise ValueError(f"fifo_priority must be an integer 0..99, got {prio!r}")
        self.fifo_priority = prio
        self.clock_every = integer_at_least("clock_every", values["clock_every"], 1)
        self.safety = SafetyConfig(**{k[len("safety."):]: (tuple(v) if isinstance(v, list) else v)
                                      for k, v in values.items() if k.startswith("safety.")})


def _port(name: str, value, *, allow_zero: bool) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not (0 if allow_zero else 1) <= value < 65536:
        raise ValueError(f"{name} must be an integer {'0' if allow_zero else '1'}..65535, got {value!r}")
    return value


class HardwareBridge(Node):
    RESEND_SAMPLE0_S = 0.2
    RESET_WAIT_S = 1.0  # composed: how long the reset service waits for the loop to take it

    def __init__(self, *, composed: bool = False, **kwargs) -> None:
        super().__init__(NODE_NAME, **c.with_own_clock(kwargs))
        self.config = cfg = BridgeConfig(declare(self, BRIDGE_SPECS))
        self.composed = composed
        # Composed: the control_loop.process.ComposedBridge whose loop is this UDP thread.
        self.composed_loop = None
        self.profile: RigLoopProfile | None = None  # composed --profile: each sample's stage stamps
        self._warning = self.get_logger().warning  # the UDP thread's log lines (composed: off it)
        self._info = self.get_logger().info
        for problem in tune_process():
            self.get_logger().warning(f"realtime tuning: {problem}")
        self.safety = SafetyLayer(cfg.safety)
        self.link = RigLink(cfg.key, cfg.rig_addr, rate_hz=cfg.rate_hz, stale_s=cfg.safety.stale_state_s,
                            hello_period_s=cfg.hello_period_s)
        self.done = Future()
        # The trial's counters, clocks and report (as sim_node's); the safety layer counts
        # the rejected commands, the rig paces the bridge (no deadlines of its own).
        self.run = PlantRun(NODE_NAME, "realtime", cfg.rate_hz, ticks=False)
        self.end_reason: str | None = None
        self._ending = False  # _finish is on its way (from the UDP thread)
        # _event publishes diagnostics from under the lock. Composed, the UDP thread alone
        # touches the link and the safety layer: no lock it could wait on.
        self._lock = contextlib.nullcontext() if composed else threading.RLock()
        self._resets = LatestValue()  # composed: reset requests, taken by the UDP thread
        self._reset_done: tuple[object, tuple[bool, str]] | None = None
        self.k = -1  # the newest published sample
        self._k_offset: int | None = None  # k = rig step + offset, once the trial clock runs
        self._rebase = False  # a restarted rig: the next state re-bases the offset
        self._sample0: protocol.StatePacket | None = None
        self._sample0_s = 0.0
        self._first_command_seq: int | None = None
        self._first_command_s = 0.0
        self._newest: protocol.StatePacket | None = None
        self._newest_k = -1
        self._last_command_time = -math.inf  # paired with /controller/state for the latency
        self._answers: dict[int, int] = {}  # command seq -> k it answered (recent only)
        self.rig_faults: Counter[str] = Counter()
        # run.latency: /joint_states published -> command received; composed: rig state in ->
        # command out
        self.round_trip = LatencyStats()  # rig clock: state sent -> command received
        self.commands_sent = 0
        self.safe_commands_sent = 0
        self.held_samples = 0
        self._last_hold_hello = 0.0
        self._trips_seen = 0
        self._held_for: protocol.StatePacket | None = None
        self._refusal_seen: str | None = None
        self._was_stale = True
        self._events: list[str] = []
        self._wait_started = time.monotonic()
        self._gate = StartGate(self._wait_started, cfg.wait_timeout_s, settle_s=0.0)

        local = source_address(cfg.rig_addr)  # on the interface that routes to the rig only
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((local, cfg.local_port))
        except OSError as exc:
            self.sock.close()
            raise ValueError(f"cannot bind {local}:{cfg.local_port} (local_port): "
                             f"{exc.strerror or exc}") from None
        self.sock.setblocking(False)
        self._held_io = HeldGilSocket(self.sock, cfg.rig_addr)  # the UDP thread's calls, GIL kept
        self.pub_state, self.pub_grf, self.pub_clock, self.pub_diag = create_plant_publishers(self)
        self.sub_cmd = None
        if not composed:
            # History 1: a bridge that fell behind forwards the newest command, never a backlog
            # of old ones (which would look fresh to the watchdog).
            # Serialized in and out (stack_contract.cdr), as the sim.
            self.sub_cmd = self.create_subscription(Float64MultiArray, c.COMMANDS, self._on_command,
                                                    c.CONTROLLER_INPUT_QOS, raw=True)
            # The command has no stamp; /controller/state (t_s) says which sample it answered.
            self.create_subscription(Float64MultiArray, c.CONTROLLER_STATE, self._on_controller_state,
                                     c.CONTROLLER_STATE_QOS, raw=True)
        self.create_service(Trigger, "~/reset_fault", self._on_reset)
        # Composed, its timers' work starts right after one of the loop's commands (CommandBeat).
        self.command_beat = NO_BEAT
        clock = steady_clock()
        self._start_timer = self.create_timer(0.005, self._try_start, clock=clock)
        self.create_timer(0.5, lambda: in_pieces(self.command_beat, self._diagnostics()), clock=clock)
        self._stop_io = threading.Event()
        self._io = threading.Thread(target=self._io_loop, name="rig_udp", daemon=True)
        self._io_starts = lambda: None
        if not composed:  # composed: started by the loop's process, which sets the priorities
            self.start_io()
            set_fifo_priority(cfg.fifo_priority, self.get_logger().warning, whole_process=True)
        if not cfg.key.authenticated:
            self.get_logger().warning(f"rig link: {cfg.key.describe()}; any local process can open a "
                                      "session while the leg is held (docs/hardware.md, Rig keys)")
        local = self.sock.getsockname()
        self.get_logger().info(
            f"rig {cfg.rig_addr[0]}:{cfg.rig_addr[1]} from {local[0]} local port {local[1]}, "
            f"{cfg.key.describe()}, "
            f"{cfg.rate_hz:g} Hz, watchdog {cfg.safety.watchdog_s * 1e3:g} ms ({cfg.safety.watchdog_mode}), "
            f"effort {cfg.safety.effort_mode} at {list(cfg.safety.effort_limit)}, "
            + (f"{cfg.n_samples} samples" if cfg.n_samples else "until stopped")
            + (", composed with the controller" if composed else ""))

    @property
    def exit_code(self) -> int:
        return self.run.exit_code

    @property
    def local_port(self) -> int:
        return self.sock.getsockname()[1]

    def record_profile(self, n_samples: int) -> None:
        """Stamp each answered sample's stages (:mod:`hardware_bridge.profile`): the kernel's
        receive stamp on every datagram from now on."""
        self._held_io.stamp_arrivals()
        self.profile = RigLoopProfile(n_samples)

    def start_io(self, on_start=None) -> None:
        """Start the UDP thread; ``on_start()`` runs first in it (the composed loop's priorities)."""
        if on_start is not None:
            self._io_starts = on_start
        self._io.start()

    def log_with(self, warning, info) -> None:
        """The UDP thread's log lines through these from now on (composed: off its thread)."""
        self._warning, self._info = warning, info

    # --- start-up ---------------------------------------------------------------------------
    def _try_start(self) -> None:
        if self.run.started or self.run.finished:
            return
        need = self.config.wait_for_subscribers
        # As sim_node: /joint_states and /grf readers (controller + recorder), /clock one fewer.
        ready = matched({"state": self.pub_state, "grf": self.pub_grf, "clock": self.pub_clock},
                        {"state": need, "grf": need, "clock": max(need - 1, 0)})
        if self.composed_loop is not None:  # composed: the controller's own readers, no command topic
            ready = ready and self.composed_loop.may_start()
        elif self.sub_cmd is not None:
            ready = ready and matched({"cmd": self.sub_cmd}, {"cmd": 1 if need else 0})
        verdict = self._gate.poll(ready, time.monotonic())
        if verdict == TIMED_OUT:
            self._finish(1, f"no controller after {self.config.wait_timeout_s:g} s")
        if verdict != START:
            return
        self._start_timer.cancel()
        self.run.begin(time.perf_counter())  # the UDP thread publishes from the next rig sample on

    # --- the UDP thread ----------------------------------------------------------------------
    def _io_loop(self) -> None:
        try:
            self._io_starts()
            self._io_periods()
        except Exception as exc:  # noqa: BLE001 - the bridge must not go on without its UDP thread
            self._finish(1, f"UDP thread failed, stopping (the rig's watchdog holds it safe): {exc!r}")
            raise

    def _io_periods(self) -> None:
        period = 1.0 / self.config.rate_hz
        while not self._stop_io.is_set():
            try:
                ready = select.select((self.sock,), (), (), period)[0]
            except (OSError, ValueError):
                return  # socket closed at shutdown
            now = time.monotonic()
            profile = self.profile
            woke_ns = time.monotonic_ns() if profile is not None else 0
            if ready:
                for _ in range(256):  # bounded: a flood cannot starve the watchdog
                    try:
                        data, addr = self._held_io.recvfrom()
                        if profile is not None:
                            profile.datagram(self._held_io.last_arrival_ns(), woke_ns)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:
                        continue  # ICMP unreachable from a rig that is down
                    self._on_datagram(data, addr, now)
                    if profile is not None:
                        woke_ns = time.monotonic_ns()  # the next datagram's turn
            self._guard(now)

    def _on_datagram(self, data: bytes, addr, now: float) -> None:
        with self._lock:
            event = self.link.receive(data, addr, now)
            if self.profile is not None:
                self.profile.mark(CHECKED)
            if event is None:
                return  # rejected (counted by reason in the link) or a repeat
            if isinstance(event, protocol.StatePacket):
                self._on_state(event, now)
            elif isinstance(event, Session):
                self._on_session(event, now)
            elif isinstance(event, Refusal):
                self._on_refusal(event)

    def _on_session(self, s: Session, now: float) -> None:
        if s.restart:
            self._rebase = True  # the trial clock runs on from the new rig's first state
            if self.config.latch_on_rig_restart:
                self.safety.latch(f"rig restarted (run {s.rig_run:#010x}); reset to resume")
            self._event(f"rig restarted (run {s.rig_run:#010x}), new session {s.session:#010x}")
        else:
            self._info(f"session {s.session:#010x} with rig run {s.rig_run:#010x}"
                       + (" (leg held)" if s.held else ""))
        self._refusal_seen = None
        self._answers.clear()  # command numbers start over in every session
        if self._k_offset is None:  # not started yet: start-up begins again in this session
            self._sample0, self._first_command_seq = None, None
        # The first command of the session confirms it to the rig (which then sends its states).
        out = self.safety.output(now)
        self._send(out.effort if out.safe_hold and not self.run.finished else (0.0, 0.0, 0.0), safe=True)

    def _on_refusal(self, r: Refusal) -> None:
        if r.reason != self._refusal_seen:
            self._refusal_seen = r.reason
            self._event(f"the rig refused a session: {r.reason}"
                        + (" (bound to another bridge that is live or drives the leg)" if r.reason == "busy"
                           else ""))

    def _on_state(self, p: protocol.StatePacket, now: float) -> None:
        if self._rebase:
            self._rebase = False
            if self._newest is not None and self._k_offset is not None:
                self._k_offset = self._newest_k + 1 - p.step
        prev = self._newest
        latched_before = self.safety.latched
        self.safety.on_state(p.q, p.dq)
        if self.safety.latched and latched_before is None:
            self._event(f"fault latched: {self.safety.latched}")
        for name in protocol.fault_names(p.faults):
            self.rig_faults[name] += 1
        if p.cmd_seq and p.cmd_latency_ns != protocol.LATENCY_UNKNOWN:
            self.round_trip.add(p.cmd_latency_ns * 1e-9)
            if self.profile is not None:
                self.profile.rig_round_trip(self._answers.get(p.cmd_seq), p.cmd_latency_ns)
        self._newest = p
        if not self.run.started or self.run.finished or self._ending:
            return  # (ending: the trial's last sample is out, nothing after it)
        if self._k_offset is None and not self._start_trial_clock(p, now, prev):
            return
        k = p.step + self._k_offset
        if k <= self.k:  # cannot happen for one session; guards the contract's monotonic stamps
            return
        if prev is not None and self.k >= 0 and p.session == prev.session:
            jump = p.step - prev.step
            lost_here = protocol.seq_delta(p.seq, prev.seq) - 1
            self.run.missed_periods += max(0, jump - 1 - lost_here)
        if p.faults & protocol.RIG_HELD:
            self.held_samples += 1
        elif self.k >= 0 and p.cmd_seq:
            answered = self._answers.get(p.cmd_seq)
            if answered is None or answered < self.k:
                self.run.late_commands += 1
        self._publish(k, p, now)
        if self.config.n_samples is not None and k + 1 >= self.config.n_samples:
            self._end(0, None)

    def _start_trial_clock(self, p: protocol.StatePacket, now: float,
                           prev: protocol.StatePacket | None) -> bool:
        """The trial clock starts when the controller answers sample 0.

        Sample 0 is the rig's state when the bridge starts (re-sent every ``RESEND_SAMPLE0_S``
        until answered, as lockstep does for every sample); the first rig state with that
        answer (or a later command) applied is sample 1. States in between, with the leg on
        its stand, are not samples of the trial. An answer the rig has not applied after
        ``RESEND_SAMPLE0_S`` (its datagram lost) is asked for again: the leg is still on its
        stand, so sample 0 is still its state, and the controller answers a sample again with
        the same command, unstepped. True once the clock runs.
        """
        if self._sample0 is None:
            self._sample0, self._sample0_s = p, now
            self._publish(0, p, now)
            return False
        first = self._first_command_seq
        if first is None or not p.cmd_seq or protocol.seq_delta(p.cmd_seq, first) < 0:
            again = now - self._sample0_s >= self.RESEND_SAMPLE0_S
            if self.composed_loop is not None and (first is None or again):
                # Composed: sample 0 asked again at every rig state until the controller has
                # its reference (the hand-shake never blocks the rig's link), then every
                # RESEND_SAMPLE0_S while the rig has none of its answers applied.
                self._sample0_s = now
                self._answer(self._sample_of(0, self._sample0), now, publish=False)
            elif self.composed_loop is None and again:
                self._sample0_s = now
                self._publish(0, self._sample0, now)
            return False
        # Sample 1, or later if the rig caught up missed periods while applying the answer.
        jump = p.step - prev.step if prev is not None and prev.session == p.session else 1
        self._k_offset = max(1, jump) - p.step
        return True

    def _sample_of(self, k: int, p: protocol.StatePacket) -> PlantSample:
        return PlantSample(k, np.array(p.q + p.dq), np.array(p.effort), p.grf)

    def sample_messages(self, sample: PlantSample, with_clock: bool = True) -> list:
        """(publisher, serialized message) pairs of sample k, as sim_node's."""
        cfg = self.config
        return sample_messages(self.pub_state, self.pub_grf, self.pub_clock if with_clock else None, sample,
                               cfg.rate_hz, cfg.clock_every, cfg.n_samples)

    def publish_sample(self, sample: PlantSample) -> None:
        for pub, data in self.sample_messages(sample):
            pub.publish(data)

    def _publish(self, k: int, p: protocol.StatePacket, now: float) -> None:
        """Sample k: to the controller's topics, or composed, answered here and handed to
        the observers."""
        resent = k == self.k  # sample 0 again: its hand-shake is timed from its first time out
        self.k = k
        self._newest_k = k
        sample = self._sample_of(k, p)
        if self.composed_loop is not None:
            self._answer(sample, now)
        else:
            if not resent:
                self.run.published(k, time.perf_counter())
            self.publish_sample(sample)
        self.run.stepped(to=k + 1)

    def _answer(self, sample: PlantSample, now: float, publish: bool = True) -> None:
        """Composed, on the UDP thread: the controller's answer to sample k through the safety
        layer to the rig at once, then the sample and the answer to the observers."""
        t_in = time.perf_counter()
        answer = self.composed_loop.answer(sample)
        profile = self.profile
        if answer is not None:
            if profile is not None:
                profile.mark(ANSWERED)
            self._command(answer.effort, now)
            if profile is not None:
                profile.mark(SENT)
            t_out = time.perf_counter()
            # Sample 0's is the start-up hand-shake, from its first time out (as control_loop's).
            self.run.answered_after(sample.k, t_out - (self.run.started_at if sample.k == 0 else t_in))
            self.run.command_arrived(t_out)  # (the trial clock starts with sample 0's answer)
        if publish:
            self.composed_loop.observe(sample, answer)
        elif answer is not None:
            self.composed_loop.observe(None, answer)
        if profile is not None and answer is not None:
            profile.answered(sample.k)

    def _command(self, values, now: float) -> None:
        """A command from the controller: through the safety layer (clamped, or rejected and
        counted), and what may go to the rig sent at once. Caller holds the lock."""
        if self.run.finished:
            return  # after the run nothing but zero goes to the rig
        verdict = self.safety.on_command(values, now)
        if verdict not in ("ok", "clamped"):
            return
        out = self.safety.output(now)
        self._send(out.effort, safe=out.safe_hold)

    def _guard(self, now: float) -> None:
        """Every rig period: a safe hold goes to the rig at once; a silent rig gets hellos;
        a run that cannot start ends with its reason."""
        with self._lock:
            request = self._resets.take()
            if request is not None:  # composed: the reset service's request
                self._reset_done = request, self._reset_now()
            stale = self.link.stale(now)
            out = self.safety.output(now)
            if self.run.finished:  # the run is over: the rig is held at zero until the bridge exits
                out = SafeOutput((0.0, 0.0, 0.0), "finished")
            elif self._k_offset is None and self.safety.latched:
                self._end(1, f"the safety layer latched before the trial started: {self.safety.latched}")
            elif (self._k_offset is None and self._first_command_seq is not None
                  and now - self._first_command_s > self.config.wait_timeout_s):
                self._end(1, f"the rig applied none of the answers to sample 0 in "
                             f"{self.config.wait_timeout_s:g} s (asked again every "
                             f"{self.RESEND_SAMPLE0_S:g} s): are its commands lost?")
            elif self.link.session is None and now - self._wait_started > self.config.wait_timeout_s:
                why = (f"refused: {self.link.last_refusal}" if self.link.last_refusal
                       else "no answer (is it running, at this address, with the same key?)")
                host, port = self.config.rig_addr
                self._end(1, f"no session with the rig at {host}:{port} after "
                             f"{self.config.wait_timeout_s:g} s: {why}")
            if out.reason == "watchdog" and self.safety.watchdog_trips > self._trips_seen:
                self._trips_seen = self.safety.watchdog_trips
                self._event(f"watchdog: no valid command for {self.config.safety.watchdog_s * 1e3:g} ms, "
                            f"{self.config.safety.watchdog_mode} effort")
            if stale and self.run.started and not self._was_stale:
                self._event(f"rig silent for {self.config.safety.stale_state_s * 1e3:g} ms")
            self._was_stale = stale
            if not self.run.finished:
                hello = self.link.hello(now)
                if hello is not None:
                    self._sendto(hello)
            if stale:
                # The controller is blind too, so its commands stop and the watchdog holds the
                # rig safe; the hold is repeated every hello period in case only states are lost.
                if out.safe_hold and now - self._last_hold_hello >= self.config.hello_period_s:
                    self._last_hold_hello = now
                    self._send(out.effort, safe=True)
            elif out.safe_hold and self._newest is not None and self._newest is not self._held_for:
                self._held_for = self._newest  # one safe command per rig state
                self._send(out.effort, safe=True)

    def _sendto(self, data: bytes) -> bool:
        try:
            self._held_io.sendto(data)
        except OSError:
            return False  # the rig is unreachable: its own watchdog holds it safe
        return True

    def _send(self, effort, *, safe: bool, close: bool = False) -> None:
        """A command in the session, if there is one. Caller holds the lock."""
        stamp = stamp_ns(max(self._newest_k, 0), self.config.rate_hz)
        data = self.link.command(effort, safe=safe, stamp_ns=stamp, close=close)
        if data is None or not self._sendto(data):
            return
        if safe:
            self.safe_commands_sent += 1
        else:
            self.commands_sent += 1
            seq = self.link.command_seq
            if self._first_command_seq is None:
                self._first_command_seq, self._first_command_s = seq, time.monotonic()
            self._answers[seq] = self._newest_k
            if len(self._answers) > 4096:
                for key in list(self._answers)[:2048]:
                    del self._answers[key]

    # --- executor thread ---------------------------------------------------------------------
    def _on_command(self, data: bytes) -> None:
        now = time.monotonic()
        try:
            values = command_from_cdr(data)
        except MessageRejected as exc:
            values = None
            reason = exc.reason
        with self._lock:
            if values is None:
                self.safety.reject(reason)
                return
            if not self.run.finished:
                self._last_command_time = time.perf_counter()
                self.run.command_arrived(self._last_command_time)
            self._command(values, now)

    def _on_controller_state(self, data: bytes) -> None:
        """Latency of sample k: its state published -> the command that answered it arrived."""
        t_s = controller_state_time_from_cdr(data)
        if t_s is None:
            return
        k = int(round(t_s * self.config.rate_hz))
        with self._lock:
            self.run.answered(k, self._last_command_time)

    def _on_reset(self, request, response):
        if self.composed:
            ok, message = self._reset_by_the_loop()
        else:
            with self._lock:
                ok, message = self._reset_now()
        response.success, response.message = ok, message
        return response

    def _reset_now(self) -> tuple[bool, str]:
        q = self._newest.q if self._newest is not None else (math.nan,) * 3
        ok, message = self.safety.reset(q)
        self._event(f"reset_fault: {message}")
        return ok, message

    def _reset_by_the_loop(self) -> tuple[bool, str]:
        """Composed: the UDP thread owns the safety layer; it takes the request at its next
        period (within a rig period) while this, the executor's thread, waits for it."""
        token = object()
        self._resets.put(token)
        deadline = time.monotonic() + self.RESET_WAIT_S
        while time.monotonic() < deadline and self._io.is_alive():
            done = self._reset_done
            if done is not None and done[0] is token:
                return done[1]
            time.sleep(0.001)
        return False, f"refused: the rig loop did not take the request within {self.RESET_WAIT_S:g} s"

    def _event(self, text: str) -> None:
        """A safety event: logged, and in /diagnostics at once (so it is in the bag);
        composed, both by the observers' thread."""
        self._events.append(text)
        self._events = self._events[-5:]
        if self.composed_loop is not None:
            self.composed_loop.outbox.put_report(self._report_event, text)
        else:
            self._report_event(text)

    def _report_event(self, text: str) -> None:
        self.get_logger().warning(text)
        if self.run.started:
            self._publish_diagnostics()

    # --- reports ------------------------------------------------------------------------------
    def summary(self) -> dict:
        """The trial's report (PlantRun's keys, as sim_node's) with the rig link's and the
        safety layer's."""
        return self.run.summary(time.perf_counter(), plant={
            "states_received": self.link.received, "states_lost": self.link.lost,
            "rig_restarts": self.link.restarts, "rig_sessions": self.link.handshakes,
            "rig_refusals": dict(self.link.refusals),
            "watchdog_trips": self.safety.watchdog_trips, "latched_fault": self.safety.latched,
            "end_reason": self.end_reason,
            "rejected_packets": dict(self.link.rejected),
            "rejected_commands": dict(self.safety.rejected),
            **{f"round_trip_{k}": v for k, v in self.round_trip.percentiles_us().items()}})

    def _publish_diagnostics(self, final: bool = False) -> None:
        in_pieces(NO_BEAT, self._diagnostics(final))

    def _diagnostics(self, final: bool = False):
        """/diagnostics in two pieces (``in_pieces``): the values, then the message."""
        if self.run.finished and not final:
            return  # the final status stays the last one (in the bag too)
        local = self.sock.getsockname() if self.sock.fileno() >= 0 else ("closed", 0)
        with self._lock:
            safety = self.safety.status()
            link = self.link.status()
            out = self.safety.output(time.monotonic())
            values = self.run.diagnostic_values(time.perf_counter(), final, plant={
                "rig": f"{self.config.rig_addr[0]}:{self.config.rig_addr[1]}",
                "local": f"{local[0]}:{local[1]}", "output": out.reason,
                "held_samples": self.held_samples, "commands_sent": self.commands_sent,
                "safe_commands_sent": self.safe_commands_sent,
                **self.round_trip.values("rig_round_trip"), **safety, **link,
                "rejected_packets_total": sum(self.link.rejected.values()),
                **{f"rejected_packets.{k}": v for k, v in sorted(self.link.rejected.items())},
                **{f"rig_flags.{k}": v for k, v in sorted(self.rig_faults.items())},
                "last_events": " | ".join(self._events) or "none"})
        level, _ = self.run.status()  # WARN: missed periods, late commands; ERROR: a failed run
        if level != ERROR and (out.reason == "watchdog" or self.link.rejected or self.safety.rejected
                               or self.link.lost):
            level = WARN
        if self.safety.latched or (self.run.started and link["rig_stale"] == "true"):
            level = ERROR
        if self.run.finished:
            state = "finished" + (f": {self.end_reason}" if self.end_reason else "")
        elif self.link.session is None:
            state = f"no session with the rig ({link['link']})"
        elif not self.run.started:
            state = "waiting for the controller"
        elif self.safety.latched:
            state = f"FAULT latched, zero effort: {self.safety.latched}"
        elif link["rig_stale"] == "true":
            state = "rig silent"
        else:
            state = {"ok": "running", "no_command": "running, zero effort until the first command",
                     "watchdog": "WATCHDOG: no valid command, safe effort"}[out.reason]
        stamp = stamp_ns(max(self.k, 0), self.config.rate_hz)  # the sample the values are of
        yield
        if self.run.finished and not final:
            return  # the run ended between the pieces: its final status stays the last one
        self.pub_diag.publish(diagnostic_cdr(stamp, NODE_NAME, level, state, values))

    def _end(self, code: int, reason: str | None) -> None:
        """End the run from the UDP thread (_finish blocks on acknowledgements)."""
        if not self._ending:
            self._ending = True
            if self.composed:  # the UDP thread owns the link: zero now, from here
                self._send((0.0, 0.0, 0.0), safe=True)
            threading.Thread(target=self._finish, args=(code, reason), daemon=True).start()

    def _finish(self, code: int, reason: str | None = None) -> None:
        with self._lock:
            if not self.run.end(code, time.perf_counter()):
                return
            self.end_reason = reason
        if reason:
            self.get_logger().error(reason)
            print(f"hardware_bridge: error: {reason}", file=sys.stderr, flush=True)
        # Leave the rig safe: zero effort now (its own watchdog would do it within its timeout).
        # Composed, the UDP thread sent it (_end) and sends it at every rig state from now on.
        if not self.composed or threading.current_thread() is self._io:
            with self._lock:
                self._send((0.0, 0.0, 0.0), safe=True)
        if self.composed_loop is not None:
            self.composed_loop.finishing()  # the observers drained, the controller's last report
        self._publish_diagnostics(final=True)
        from rclpy.duration import Duration

        for pub in (self.pub_state, self.pub_grf, self.pub_clock, self.pub_diag):
            pub.wait_for_all_acked(Duration(seconds=2.0))
        with self._lock:  # the UDP thread still adds latency samples
            summary = self.summary()
        print_report("BRIDGE_SUMMARY", summary)
        self.get_logger().info(f"done: {summary}")
        if not self.done.done():
            self.done.set_result(code)

    def destroy_node(self) -> None:
        self._stop_io.set()
        if self._io.is_alive():
            self._io.join(timeout=1.0)
        with self._lock:  # end the session: the rig holds the leg and may take the next one
            self._send((0.0, 0.0, 0.0), safe=True, close=True)
        if not self.run.finished:  # stopped before the end of its run (Ctrl-C, launch.sh stopping it)
            if self.composed_loop is not None:
                self.composed_loop.finishing()
            with self._lock:
                summary = self.summary()
            print_report("BRIDGE_SUMMARY", summary)
            # The last word in the bag is the state at the stop, not a periodic report up
            # to 0.5 s older (a watchdog trip just before the stop was missing from it).
            from rclpy.duration import Duration

            self._publish_diagnostics(final=True)
            self.pub_diag.wait_for_all_acked(Duration(seconds=1.0))
        self.sock.close()
        super().destroy_node()


def main(args=None) -> int:
    from stack_common.node_main import run_node

    return run_node(HardwareBridge, args)


if __name__ == "__main__":
    sys.exit(main())
