"""controller_node: the adaptive impedance controller (Eqs. 8–12, 21, 24, 27) at 1 kHz.

A thin skin over :class:`prosthesis_core.controller.AdaptiveImpedanceController`:
messages are validated and converted to arrays (joints by name, stack_common),
:class:`controller_node.session.ControllerSession` pairs state, GRF and reference of
one sample and steps the core, and the node publishes the effort and the
controller's internals. Every gain, φ, impedance matrix, rate, limit and timeout
is a ROS parameter (``--params-file ros2_ws/config/paper_gains.yaml``) with a typed
descriptor and the core's range (:mod:`prosthesis_core.bounds`); a runtime set is validated by
:func:`prosthesis_core.gains_file.parameters_from_mapping` and applied after it is accepted
(``stack_common.parameters``). The rate and the start-up settings are read-only.

Standalone, the node answers /joint_states and /grf from its executor's callbacks.
Composed with the plant in one process (``control_loop``, ``composed=True``), it
subscribes to neither: the loop thread steps the session for each sample
(:class:`controller_node.composed.LoopController`), the references reach it through a
window the executor thread fills (never a wait on the loop's side), a parameter set is
handed to the loop's next tick, and the node publishes for observers only.
"""

from __future__ import annotations

import sys
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import WrenchStamped
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from trajectory_msgs.msg import JointTrajectory

from prosthesis_core.bounds import Bound
from prosthesis_core.gains_file import (
    ALL_KEYS,
    PARAMETER_BOUNDS,
    ControllerParameters,
    ParameterFileError,
    parameters_from_mapping,
)
from prosthesis_core.plant import sample_time
from stack_common import contract as c
from stack_common.conversions import (
    MessageRejected,
    command_cdr,
    controller_state_cdr,
    grf_from_cdr,
    joint_state_from_cdr,
    reference_from_cdr,
)
from stack_common.diagnostics import ERROR, OK, WARN, diagnostic_cdr
from stack_common.handover import NO_BEAT, LatestValue, ReferenceWindow, in_pieces
from stack_common.parameters import (
    FIFO_PRIORITY,
    WAIT_FOR_SUBSCRIBERS,
    WAIT_TIMEOUT_S,
    Spec,
    declare,
    install_callbacks,
)
from stack_common.polled import PolledSubscriptions
from stack_common.ros_time import DISCOVERY_SETTLE_S, matched, set_fifo_priority, steady_clock
from stack_contract.topics import Qos

from .report import ControllerCounters
from .session import STARTUP_TIMEOUT_S, ControllerSession

# References taken per watchdog period (5 ms by default): five times the 1 kHz need, so a
# backlog drains while states go on being answered between the takes. Composed, the take
# runs in pieces of REFERENCE_PIECE, each after a beat of its own (in_pieces): a backlog's
# 25 at once held the GIL for up to ~0.5 ms, into the next state's arrival. A piece holds
# more than a period's five, so a take without a backlog is one piece.
REFERENCE_BATCH = 25
REFERENCE_PIECE = 8
GAIN_PARAMETERS = tuple(k for k in ALL_KEYS if k != "use_sim_time")  # rclpy declares use_sim_time
_DESCRIPTIONS = {
    "Kd": "robust gain Kd per joint, hip_vertical, thigh, knee (Eq. 21)",
    "lambda": "sliding-surface slope λ per joint (Eq. 9)",
    "mu": "adaptation weights μ1..μ8 (Eq. 27 adapts p̂ at the rate μ⁻¹)",
    "phi": "boundary-layer width φ per joint (Eqs. 21, 24)",
    "adaptation_bound": "p̂ kept within ± this fraction of its nominal value after each update; 0: "
                        "unbounded, the paper's Eq. 27",
    "impedance_mass": "target impedance Mr per joint (Eq. 8)",
    "impedance_damping": "target impedance Br per joint (Eq. 8)",
    "impedance_stiffness": "target impedance Kr per joint (Eq. 8)",
    "rate_hz": "control rate: sample k is at t_k = k / rate_hz",
    "effort_limit": "every command clamped to ± this per joint (counted on /diagnostics)",
    "state_timeout_s": "no valid state this long (wall time): zero effort",
    "max_state_age_s": "a state older than the newest stamp by more than this is stale",
    "reference_timeout_s": "a state waiting this long for its GRF or reference: zero effort",
}
_DEFAULTS = ControllerParameters().to_ros_parameters()
INPUT_DEPTH = Bound(1, 1024, "messages", "a reader's history; a lockstep run has one real sample in "
                    "flight, 1024 hold a second of a 1 kHz plant", integer=True)
# Settable while running, except the rate (every stamp depends on it).
GAIN_SPECS = tuple(Spec(k, _DEFAULTS[k], _DESCRIPTIONS[k], PARAMETER_BOUNDS[k], read_only=k == "rate_hz")
                   for k in GAIN_PARAMETERS)
NODE_SPECS = (
    Spec("wait_for_subscribers", 1, "matched readers of /effort_controller/commands before the first "
         "answer (the plant, plus the recorder when one runs), so no answer is lost to discovery",
         WAIT_FOR_SUBSCRIBERS, read_only=True),
    Spec("watchdog_period_s", 0.005, "how often the watchdog checks for missing states and references",
         Bound(0.0, 1.0, "s", "the check period bounds how late state_timeout_s is enforced",
               low_open=True), read_only=True),
    Spec("fifo_priority", 0, "> 0: SCHED_FIFO at this priority for the whole process (a rig's "
         "real-time run)", FIFO_PRIORITY, read_only=True),
    Spec("startup_timeout_s", STARTUP_TIMEOUT_S, "sample 0's wait for its GRF and reference "
         "(session.py): discovery can be slow", WAIT_TIMEOUT_S, read_only=True),
    # A reference node slow at the start (a loaded machine) once left sample 48 without its
    # reference, and the leg was lost. With 100, on the rig, the reference node's start-up
    # burst stalled as the 1 kHz loop began (reference 100 out at 7 ms, 129 at 276 ms), and
    # sample 129 lacked its reference: 400 of its 500 leave that burst the start's margin.
    Spec("start_lookahead", 400, "composed, realtime: the first period waits (at most "
         "startup_timeout_s) until the references reach this many samples past sample 0, so a "
         "reference node slow to start costs no answers; 0: no wait",
         Bound(0, c.REFERENCE_QOS.depth - 1, "samples", "below the reference node's look-ahead (500; "
               "beyond it the wait lasts startup_timeout_s) and the /reference history",
               integer=True), read_only=True),
    # 1: a controller that fell behind answers the newest sample, not a backlog (realtime). In
    # lockstep at most one real sample is in flight, and a deeper history (launch.sh: 16) keeps
    # a stray message on the topic from displacing it (with 1, one displaced state stalled the
    # lockstep run for state_timeout_s).
    Spec("input_depth", 1, "history of the /joint_states and /grf readers (1: the newest only; "
         "launch.sh gives 16 in lockstep; composed with the plant there are none)", INPUT_DEPTH,
         read_only=True),
)


def validate_gains(values: dict) -> ControllerParameters:
    try:
        return parameters_from_mapping(values, origin="controller_node")
    except ParameterFileError as exc:
        raise ValueError(str(exc)) from None


class ControllerNode(Node):
    def __init__(self, *, composed: bool = False, **kwargs) -> None:
        super().__init__(c.CONTROLLER_NODE, **c.with_own_clock(kwargs))
        values = {**declare(self, GAIN_SPECS), **declare(self, NODE_SPECS)}
        params = self._validate({k: values[k] for k in GAIN_PARAMETERS})
        self.composed = composed
        self.session = ControllerSession(params)
        # Composed, the loop thread owns the session: an accepted set is applied at its next tick.
        self.parameter_sets = LatestValue()
        install_callbacks(self, GAIN_SPECS, self._validate,
                          self.parameter_sets.put if composed else self.session.update_parameters)
        wait = values["wait_for_subscribers"]
        self.wait_for_subscribers = wait
        self.session.startup_timeout_s = values["startup_timeout_s"]
        self.start_lookahead = values["start_lookahead"]
        self.ready = wait == 0
        self._matched_at = None
        self.counters = ControllerCounters(self.get_logger().warning)
        self.references = ReferenceWindow() if composed else None
        if composed:
            self.counters.separate_reference_rejects()  # the executor thread takes references
        self._reported_final = False
        # Composed, the loop thread makes the final report while the executor's timer goes on.
        self._diagnostics_lock = threading.Lock()

        self.pub_cmd = self.create_publisher(Float64MultiArray, c.COMMANDS, c.COMMAND_QOS)
        self.pub_state = self.create_publisher(Float64MultiArray, c.CONTROLLER_STATE, c.CONTROLLER_STATE_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, c.DIAGNOSTICS, c.DIAGNOSTICS_QOS)
        # References are published far ahead (the reference node's look-ahead): taken in
        # batches by a timer, or when a state's own is not in yet, instead of a callback
        # each (which arrived ten at a time, on the critical path of every 10th step).
        self._polled = PolledSubscriptions(self)
        self.sub_reference = self._polled.create(JointTrajectory, c.REFERENCE, c.REFERENCE_QOS)
        # Composed, its timers' work starts right after one of the loop's commands (CommandBeat).
        self.command_beat = NO_BEAT
        clock = steady_clock()
        period = values["watchdog_period_s"]
        if composed:
            self.create_timer(period, lambda: in_pieces(self.command_beat, self._reference_intake()),
                              clock=clock)
        else:
            # Serialized in and out (stack_contract.cdr): rclpy's message conversion was a fifth
            # of this node's time on the lockstep critical path.
            inputs = c.qos_profile(Qos(values["input_depth"]))
            self.create_subscription(WrenchStamped, c.GRF, self._on_grf, inputs, raw=True)
            self.create_subscription(JointState, c.JOINT_STATES, self._on_state, inputs, raw=True)
            self.create_timer(period, self._on_watchdog, clock=clock)
            set_fifo_priority(values["fifo_priority"], self.get_logger().warning, whole_process=True)
        self.create_timer(0.5, lambda: in_pieces(self.command_beat, self._diagnostics()), clock=clock)
        g = params.gains
        bound = (f"adaptation bound ±{g.adaptation_bound:g} of nominal p̂" if g.adaptation_bound
                 else "p̂ unbounded")
        self.get_logger().info(f"Kd {g.Kd}, lambda {g.lam}, mu {g.mu}, phi {g.phi}, {bound}, "
                               f"{params.node['rate_hz']:g} Hz, effort_limit {params.node['effort_limit']}"
                               + (", composed with the plant" if composed else ""))

    # The counters by their old names (tests and tools read them).
    @property
    def rejects(self):
        return self.counters.rejects

    @property
    def latency(self):
        return self.counters.latency

    def _validate(self, values: dict) -> ControllerParameters:
        return validate_gains({**values, "use_sim_time": self.get_parameter("use_sim_time").value})

    # --- inputs ------------------------------------------------------------------------
    def _on_state(self, data: bytes) -> None:
        t0 = time.perf_counter()
        try:
            sample = joint_state_from_cdr(data, self.session.rate_hz)
        except MessageRejected as exc:
            self.rejects.reject(exc.reason, exc.detail)
            self.session.state_rejected()
            return
        now = time.monotonic()
        if sample.k not in self.session.references:
            self._take_references(now, until_k=sample.k)
        answer, rejected = self.session.on_state(sample, now, self._is_ready())
        self._report(rejected)
        self._answer(answer, t0)

    def _on_grf(self, data: bytes) -> None:
        t0 = time.perf_counter()
        now = time.monotonic()
        try:
            rejected = self.session.on_grf(grf_from_cdr(data, self.session.rate_hz), now)
        except MessageRejected as exc:
            self.rejects.reject(exc.reason, exc.detail)
            return
        if rejected:
            self._report(rejected)
            return
        self._answer(self.session.try_step(now, self._is_ready()), t0)

    def _reference_intake(self):
        """The timer's take: ``REFERENCE_BATCH`` at most, in pieces of ``REFERENCE_PIECE``
        at most (``in_pieces``), ending once a piece finds fewer waiting."""
        left = REFERENCE_BATCH
        while True:
            piece = min(REFERENCE_PIECE, left)
            took = self._take_references(limit=piece)
            left -= took
            if took < piece or left == 0:
                return
            yield

    def _take_references(self, now: float | None = None, until_k: int | None = None,
                         limit: int = REFERENCE_BATCH) -> int:
        """/reference messages waiting, oldest first, into the session, or composed into the
        loop's window (a bad one counted, one from the future too: composed, a reference far
        ahead would take the slot of a near one).

        At most ``limit`` a call (the timer's); ``until_k``: as many as it takes for sample
        until_k's own to be in (a state waiting for it), and no more; how many it took. The
        reference node publishes its whole look-ahead (500) as it starts: taken at once, by
        sample 0's state and the timer, it held the executor for milliseconds at a time and
        the controller saw one state in seven over the realtime loop's first 50 ms (the
        others superseded, the plant holding stale efforts), where the leg was lost."""
        now = time.monotonic() if now is None else now
        rate = self.session.rate_hz
        took = 0
        while (took < limit if until_k is None else until_k not in self.session.references) \
                and (taken := self.sub_reference.take()) is not None:
            took += 1
            try:
                sample = reference_from_cdr(taken[0], rate)
            except MessageRejected as exc:
                self.counters.reference_rejects.reject("reference_" + exc.reason, exc.detail)
                continue
            if self.references is not None:
                rejected = self.session.reference_rejected(sample, now)
                if not rejected:
                    self.references.put(sample.k, sample.reference)
            else:
                rejected = self.session.on_reference(sample, now)
            for reason, detail in rejected:
                self.counters.reference_rejects.reject("reference_" + reason, detail)
        return took

    def is_ready(self) -> bool:
        """Its readers (the plant and the recorder on the commands, the recorder on
        /controller/state) and a reference node matched, and the discovery settled."""
        return self._is_ready()

    def _is_ready(self) -> bool:
        if not self.ready:
            # The plant (and recorder) on the commands; the recorder on /controller/state; a
            # reference node up (one slow to start must not cost sample 0 its reference).
            need = self.wait_for_subscribers
            if self._matched_at is None and matched(
                    {"cmd": self.pub_cmd, "state": self.pub_state, "reference": self.sub_reference},
                    {"cmd": need, "state": max(need - 1, 0), "reference": 1}):
                self._matched_at = time.monotonic()
            # as the plant: let the readers' side of discovery settle before the first answer
            self.ready = (self._matched_at is not None
                          and time.monotonic() - self._matched_at >= DISCOVERY_SETTLE_S)
            if self.ready and self.session.pending is not None:
                self.session.pending_since = time.monotonic()  # its reference wait starts now
        return self.ready

    def _report(self, rejected) -> None:
        self.counters.report(rejected)

    # --- outputs -----------------------------------------------------------------------
    def _answer(self, answer, t0: float) -> None:
        if answer is None:  # waiting for GRF / reference, or for the plant's reader to match
            return
        self.pub_cmd.publish(command_cdr(answer.effort))
        self.counters.latency.add(time.perf_counter() - t0)
        self.counters.commands.tick()
        if answer.stepped:
            self.pub_state.publish(controller_state_cdr(sample_time(answer.k, self.session.rate_hz),
                                                        answer.monitor, answer.effort, answer.te_hat))

    def publish_answer(self, answer) -> None:
        """Composed: the command and controller state of an answer, for observers (called
        by the loop's observer thread; the loop applied the effort already)."""
        self.pub_cmd.publish(command_cdr(answer.effort))
        if answer.stepped:
            self.pub_state.publish(controller_state_cdr(sample_time(answer.k, self.session.rate_hz),
                                                        answer.monitor, answer.effort, answer.te_hat))

    def _on_watchdog(self) -> None:
        now = time.monotonic()
        self._take_references(now)
        if self.session.pending is not None and self._is_ready():
            self._answer(self.session.try_step(now), time.perf_counter())
        answer, rejected, message = self.session.watchdog(now)
        self._report(rejected)
        if message is not None:
            self.counters.watchdog_said(message)
        if answer is not None:
            self.pub_cmd.publish(command_cdr(answer.effort))

    def publish_diagnostics(self, final: bool = False) -> None:
        self._publish_diagnostics(final)

    def _publish_diagnostics(self, final: bool = False) -> None:
        in_pieces(NO_BEAT, self._diagnostics(final))

    def _diagnostics(self, final: bool = False):
        """/diagnostics in two pieces (``in_pieces``): the values, then the message."""
        with self._diagnostics_lock:
            if self._reported_final and not final:
                return  # the final report is the last one
            stamp = self.get_clock().now().nanoseconds
            level, message = self.counters.status(self.session, OK, WARN, ERROR)
            values = self.counters.values(self.session, final)
            yield
            self.pub_diag.publish(diagnostic_cdr(stamp, c.CONTROLLER_NODE, level, message, values))

    def report_final(self) -> None:
        """The last word on /diagnostics (and in the bag) is the run's whole record: the
        periodic report may be up to 0.5 s older (a zero-effort episode near the end)."""
        if self._reported_final:
            return
        self._reported_final = True
        from rclpy.duration import Duration

        try:
            self._publish_diagnostics(final=True)
            self.pub_diag.wait_for_all_acked(Duration(seconds=1.0))
        except Exception:  # noqa: BLE001 - a context already shut down: nothing to publish into
            pass

    def destroy_node(self) -> None:
        self.report_final()
        self._polled.destroy()
        super().destroy_node()


def main(args=None) -> int:
    from stack_common.node_main import run_node

    return run_node(ControllerNode, args)


if __name__ == "__main__":
    sys.exit(main())
