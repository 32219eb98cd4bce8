"""sim_node: the simulated leg on the treadmill, a thin skin over PlantSimulator.

Publishes sample k (/joint_states, /grf, /clock, all stamped t_k = k / rate) and
integrates one period with the command held (zero-order hold), as the offline loop
of :mod:`prosthesis_core.closed_loop` does (:mod:`sim_node.session` decides):

* ``lockstep`` (default): sample k+1 is published only after the command answering
  sample k has arrived, so a run equals ``tuner evaluate`` sample for sample;
* ``realtime``: a 1 kHz wall-clock loop (:class:`stack_common.fixed_rate.FixedRateLoop`)
  applies the newest command, like a rig, and counts missed periods, late commands and
  the state→command latency.

Standalone, the node reads /effort_controller/commands. Composed with the controller
in one process (``control_loop``, ``composed=True``), it subscribes to no command: the
loop steps the plant and the controller in one thread and the node publishes for
observers only.

Commands are read by the contract's rules (``stack_contract.rules``): one that is not
three finite efforts within the effort bound (1e4 N, N·m) is rejected, counted, and zero
effort is applied over that period instead; the plant never integrates it. A state that
leaves the contract's bounds (a leg that ran away) is never published: the trial ends
there, exit status 1, ``sim_node: error: ...`` saying which value.

The latency statistics are the loop's, samples 1 on: sample 0 waits for the controller
to come up (``first_answer_ms`` reports that hand-shake on its own).
"""

from __future__ import annotations

import math
import sys
import threading
import time
from dataclasses import fields

import numpy as np
from rclpy.node import Node
from rclpy.task import Future
from std_msgs.msg import Float64MultiArray

from prosthesis_core.bounds import RATE_HZ, SCALE, SUBSTEPS, TRIAL_DURATION_S, Bound, bound_of
from prosthesis_core.closed_loop import X0_CHOICES, ClosedLoopSettings, plant_for
from prosthesis_core.gait import GAIT_PERIOD_S, GaitFileError, load_gait
from prosthesis_core.params import LegParams, TreadmillParams
from prosthesis_core.plant import PlantConfig, PlantSimulator, last_sample_time
from stack_common import contract as c
from stack_common.cli_args import print_report
from stack_common.conversions import (
    MessageRejected,
    command_from_cdr,
    controller_state_time_from_cdr,
    stamp_ns,
)
from stack_common.diagnostics import diagnostic_cdr
from stack_common.fixed_rate import FixedRateLoop, Overrun
from stack_common.handover import NO_BEAT, in_pieces
from stack_common.parameters import (
    CLOCK_EVERY,
    FIFO_PRIORITY,
    WAIT_FOR_SUBSCRIBERS,
    WAIT_TIMEOUT_S,
    Spec,
    declare,
    integer_at_least,
)
from stack_common.plant_endpoints import CLOCK_EVERY_DEFAULT, create_plant_publishers, sample_messages
from stack_common.plant_run import START, TIMED_OUT, PlantRun, PlantSample, StartGate
from stack_common.ros_time import DISCOVERY_SETTLE_S, matched, set_fifo_priority, steady_clock

from .session import STATE_RULE, SimSession

MODES = ("lockstep", "realtime")
# Realtime: a stall of up to 50 periods is caught up (each period still one sample); a longer
# one (the machine, or a stopped process) is skipped, not replayed as a burst of samples.
SIM_OVERRUN = Overrun(catch_up_limit=50)


_READ_ONLY = {"read_only": True}  # a run's plant is fixed: restart the node to change it
SIM_SPECS = (
    Spec("mode", "lockstep", "lockstep: sample k+1 waits for the answer to sample k (equals tuner "
         "evaluate); realtime: a wall-clock loop applies the newest command", choices=MODES, **_READ_ONLY),
    Spec("rate_hz", c.DEFAULT_RATE_HZ, "sample rate: sample k is at t_k = k / rate_hz", RATE_HZ,
         **_READ_ONLY),
    Spec("substeps", 4, "RK4 sub-steps per period", SUBSTEPS, **_READ_ONLY),
    Spec("duration_s", 4.0, "trial length (0: run until stopped)",
         TRIAL_DURATION_S,
         **_READ_ONLY),
    Spec("scale", 1.0, "factor on the leg's uncertain parameters (the robustness study, docs/equations.md)",
         SCALE, **_READ_ONLY),
    Spec("scale_geometry", False, "scale the link lengths l2, l3 too", **_READ_ONLY),
    Spec("x0", "desired", "initial state: the desired gait's at t = 0, or the paper's",
         choices=X0_CHOICES, **_READ_ONLY),
    Spec("initial_state", [0.0], "initial state [q1 m, q2 rad, q3 rad, q̇1 m/s, q̇2 rad/s, q̇3 rad/s], "
         "overrides x0", Bound(-100.0, 100.0, "m | rad | m/s | rad/s", "the hip travels ±0.5 m, an "
                               "angle stays within a turn, no leg moves at 100 m/s or rad/s"),
         constraints="[0.0] (one entry: not given) or 6 numbers", **_READ_ONLY),
    Spec("gait_csv", "", "desired gait CSV (\"\": the bundled CSU gait; x0 = desired needs qd(0))",
         **_READ_ONLY),
    Spec("gait_period_s", 0.0, "loop gait_csv at this period, as the reference node does (x0 = desired: "
         "the same qd(0))", GAIT_PERIOD_S, **_READ_ONLY),
    Spec("wait_for_subscribers", 1, "matched readers of /joint_states and /grf before sample 0",
         WAIT_FOR_SUBSCRIBERS, **_READ_ONLY),
    Spec("wait_timeout_s", 30.0, "start-up: no controller this long ends the run (exit 1)",
         WAIT_TIMEOUT_S, **_READ_ONLY),
    Spec("fifo_priority", 0, "> 0: the plant's threads run SCHED_FIFO at this priority (the rig's "
         "control loop)", FIFO_PRIORITY, **_READ_ONLY),
    Spec("clock_every", CLOCK_EVERY_DEFAULT, "/clock carries every n-th sample "
         "(stack_common.plant_endpoints)", CLOCK_EVERY, **_READ_ONLY),
    *(Spec(f"leg.{f.name}", f.default, f"leg parameter {f.name} (paper Table I)",
           bound_of(LegParams, f.name), **_READ_ONLY) for f in fields(LegParams)),
    *(Spec(f"treadmill.{f.name}", f.default, f"treadmill parameter {f.name} (Eqs. 2-4)",
           bound_of(TreadmillParams, f.name), **_READ_ONLY) for f in fields(TreadmillParams)),
)
SIM_DEFAULTS = {spec.name: spec.default for spec in SIM_SPECS}


class SimConfig:
    """The validated sim parameters (built from the flat ROS mapping)."""

    def __init__(self, values: dict) -> None:
        mode = values["mode"]
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        self.mode = mode
        duration = float(values["duration_s"])
        if not (math.isfinite(duration) and duration >= 0):
            raise ValueError(f"duration_s must be >= 0 (0 = until stopped), got {duration!r}")
        substeps = values["substeps"]
        if isinstance(substeps, bool) or not isinstance(substeps, int):
            raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")
        self.wait_for_subscribers = integer_at_least("wait_for_subscribers",
                                                     values["wait_for_subscribers"], 0)
        self.wait_timeout_s = float(values["wait_timeout_s"])
        self.fifo_priority = int(values["fifo_priority"])
        self.clock_every = integer_at_least("clock_every", values["clock_every"], 1)
        self.settings = ClosedLoopSettings(
            rate_hz=float(values["rate_hz"]), duration_s=duration if duration > 0 else 1.0,
            substeps=substeps, scale=float(values["scale"]),
            scale_geometry=bool(values["scale_geometry"]), x0=values["x0"])
        self.duration_s = duration
        self.n_samples = self.settings.n_samples if duration > 0 else None
        leg = LegParams.from_mapping({k[4:]: v for k, v in values.items() if k.startswith("leg.")})
        self.treadmill = TreadmillParams.from_mapping(
            {k[10:]: v for k, v in values.items() if k.startswith("treadmill.")})
        self.plant_leg = plant_for(self.settings, self.settings.scale, leg)
        initial = np.asarray(values["initial_state"], dtype=np.float64)
        if initial.shape == (6,):
            if not np.all(np.isfinite(initial)):
                raise ValueError(f"initial_state must be 6 finite numbers, got {initial.tolist()}")
            self.x0 = initial
        elif initial.shape == (1,):
            period = values["gait_period_s"]  # its range checked by the parameter's spec
            try:  # the reference node's rules: the same qd(0)
                gait = load_gait(values["gait_csv"] or None, period_s=float(period) if period else None,
                                 last_sample_s=last_sample_time(duration, self.settings.rate_hz))
            except GaitFileError as exc:
                raise ValueError(str(exc)) from None
            self.x0 = self.settings.initial_state(gait)
        else:
            raise ValueError(f"initial_state must have 6 entries, got {initial.size}")
        outside = STATE_RULE.violation(self.x0.tolist())
        if outside is not None:
            raise ValueError(f"initial state outside the contract's bounds: {outside.detail}")

    @property
    def rate_hz(self) -> float:
        return self.settings.rate_hz


class SimNode(Node):
    def __init__(self, *, composed: bool = False, **kwargs) -> None:
        super().__init__(c.SIM_NODE, **c.with_own_clock(kwargs))
        self.config = SimConfig(declare(self, SIM_SPECS))
        cfg = self.config
        self.composed = composed
        self.run = PlantRun(c.SIM_NODE, cfg.mode, cfg.rate_hz, self.get_logger().warning)
        self.session = SimSession(PlantSimulator(cfg.plant_leg, cfg.treadmill,
                                                 PlantConfig(cfg.rate_hz, cfg.settings.substeps), cfg.x0),
                                  self.run, cfg.n_samples)
        self.done = Future()
        self.composed_loop = None  # composed: the control_loop.process.ComposedLoop that drives it
        self._gate = StartGate(time.monotonic(), cfg.wait_timeout_s,
                               DISCOVERY_SETTLE_S if cfg.wait_for_subscribers else 0.0)
        self._rt_thread_started = False

        self.pub_state, self.pub_grf, self.pub_clock, self.pub_diag = create_plant_publishers(self)
        self.sub_cmd = None
        # Composed, its timers' work starts right after one of the loop's commands (CommandBeat).
        self.command_beat = NO_BEAT
        clock = steady_clock()
        if not composed:
            # Serialized in and out (stack_contract.cdr), off rclpy's message conversion.
            self.sub_cmd = self.create_subscription(Float64MultiArray, c.COMMANDS, self._on_command,
                                                    c.COMMAND_QOS, raw=True)
            if cfg.mode == "realtime":
                # The command has no stamp; /controller/state (t_s) says which sample it answered.
                self.create_subscription(Float64MultiArray, c.CONTROLLER_STATE, self._on_controller_state,
                                         c.CONTROLLER_STATE_QOS, raw=True)
            self._start_timer = self.create_timer(0.005, self._try_start, clock=clock)
        self.create_timer(0.5, lambda: in_pieces(self.command_beat, self._diagnostics()), clock=clock)
        self.get_logger().info(
            f"{cfg.mode}, {cfg.rate_hz:g} Hz, {cfg.settings.substeps} RK4 sub-steps, scale "
            f"{cfg.settings.scale:g}, " + (f"{cfg.n_samples} samples" if cfg.n_samples else "until stopped")
            + (", composed with the controller" if composed else ""))

    @property
    def rejects(self):
        return self.run.rejects

    @property
    def exit_code(self) -> int:
        return self.run.exit_code

    @property
    def k(self) -> int:
        return self.session.k

    # --- start-up: wait until the readers are matched, so sample 0 is not lost ----------
    def readers_matched(self) -> bool:
        need = self.config.wait_for_subscribers
        ready = matched({"state": self.pub_state, "grf": self.pub_grf, "clock": self.pub_clock},
                        {"state": need, "grf": need, "clock": max(need - 1, 0)})
        if self.sub_cmd is not None:
            ready = ready and matched({"cmd": self.sub_cmd}, {"cmd": 1 if need else 0})
        return ready

    def start_verdict(self) -> str:
        """WAIT, START or TIMED_OUT (stack_common.plant_run.StartGate); a time-out says why."""
        verdict = self._gate.poll(self.readers_matched(), time.monotonic())
        if verdict == TIMED_OUT:
            need = self.config.wait_for_subscribers
            self.get_logger().error(
                f"no controller after {self.config.wait_timeout_s:g} s: /joint_states has "
                f"{self.pub_state.get_subscription_count()} reader(s), need {need}"
                + ("" if self.sub_cmd is None else
                   f"; /effort_controller/commands has {self.sub_cmd.get_publisher_count()} writer(s)"))
        return verdict

    def _try_start(self) -> None:
        if self.run.started or self.run.finished:
            return
        verdict = self.start_verdict()
        if verdict == TIMED_OUT:
            self.finish(1)
        if verdict != START:
            return
        self._start_timer.cancel()
        self.run.begin(time.perf_counter())
        set_fifo_priority(self.config.fifo_priority, self.get_logger().warning, whole_process=True)
        # Sample 0 waits for its answer in both modes; realtime then runs on the wall clock.
        self._publish(self.session.sample())

    # --- samples out ----------------------------------------------------------------------
    def sample_messages(self, sample: PlantSample, with_clock: bool = True) -> list:
        """(publisher, serialized message) pairs of sample k: /grf, /joint_states, and /clock
        on its decimation (unless ``with_clock`` is False); the GRF first, so a controller
        has it when the state arrives."""
        cfg = self.config
        return sample_messages(self.pub_state, self.pub_grf, self.pub_clock if with_clock else None, sample,
                               cfg.rate_hz, cfg.clock_every, cfg.n_samples)

    def _publish(self, sample: PlantSample) -> None:
        (grf_pub, grf), (state_pub, state), *clock = self.sample_messages(sample)
        grf_pub.publish(grf)
        self.session.published(sample.k, time.perf_counter())
        state_pub.publish(state)
        for pub, data in clock:
            pub.publish(data)

    def left_bounds(self, why: str) -> None:
        """The plant left the contract's bounds (SimSession.advance): said on the log and
        on stderr; the caller ends the run with exit status 1."""
        self.get_logger().error(why)
        print(f"sim_node: error: {why}", file=sys.stderr, flush=True)

    def _advance(self, effort: np.ndarray) -> bool:
        """One period integrated; False when the leg left the contract's bounds: the trial
        has ended, the new state unpublished."""
        why = self.session.advance(effort)
        if why is None:
            return True
        self.left_bounds(why)
        self.finish(1)
        return False

    # --- commands -------------------------------------------------------------------
    def _on_command(self, data: bytes) -> None:
        now = time.perf_counter()
        try:
            effort = command_from_cdr(data)
        except MessageRejected as exc:
            self.run.rejects.reject(exc.reason, exc.detail + " (zero effort applied instead)")
            effort = np.zeros(3)
        advance = self.session.on_command(effort, now)
        if not self.run.started or self.run.finished:
            return
        if self.config.mode == "realtime":
            if not self._rt_thread_started:  # the controller is up: start the 1 kHz loop
                self._rt_thread_started = True
                threading.Thread(target=self._realtime_loop, name="plant_1kHz", daemon=True).start()
            return
        if advance:
            if not self._advance(effort):
                return
            if self.session.complete:
                self.finish(0)
            else:
                self._publish(self.session.sample())

    # --- realtime -------------------------------------------------------------------------
    def _on_controller_state(self, data: bytes) -> None:
        """Latency of sample k: its state published → the command that answered it arrived."""
        t_s = controller_state_time_from_cdr(data)
        if t_s is None:
            return
        self.session.answered(int(round(t_s * self.config.rate_hz)))

    def _realtime_loop(self) -> None:
        set_fifo_priority(self.config.fifo_priority, self.get_logger().warning, whole_process=True)
        loop = FixedRateLoop(self.config.rate_hz, SIM_OVERRUN)
        loop.start()  # sample 0 is answered: step now
        self.get_logger().info("sample 0 answered: the 1 kHz loop starts")  # once, and after start():
        # a process stopped from here on misses periods of a running loop (its tests rely on it)
        while not self.run.finished:
            tick = loop.next()
            self.run.missed_periods = loop.missed_periods
            self.run.tick_was_late(tick.wake_lateness_ns * 1e-9)
            if not self._advance(self.session.realtime_effort()):
                return
            if self.session.complete:
                self.finish(0)
                return
            self._publish(self.session.sample())

    # --- reports --------------------------------------------------------------------------
    def summary(self) -> dict:
        return self.run.summary(time.perf_counter())

    def _publish_diagnostics(self, final: bool = False) -> None:
        in_pieces(NO_BEAT, self._diagnostics(final))

    def _diagnostics(self, final: bool = False):
        """/diagnostics in two pieces (``in_pieces``): the values, then the message."""
        if self.run.finished and not final:
            return  # the final report is the last one
        level, state = self.run.status()
        values = self.run.diagnostic_values(time.perf_counter(), final)
        stamp = stamp_ns(self.k, self.config.rate_hz)  # the sample the values are of
        yield
        if self.run.finished and not final:
            return  # the run ended between the pieces: its final report stays the last one
        self.pub_diag.publish(diagnostic_cdr(stamp, c.SIM_NODE, level, state, values))

    def finish(self, code: int) -> None:
        """The run is over: the final report, every reader acknowledged, the summary line."""
        if not self.run.end(code, time.perf_counter()):
            return
        self._publish_diagnostics(final=True)
        # Every reader (the recorder above all) has the last samples before we go.
        from rclpy.duration import Duration

        for pub in (self.pub_state, self.pub_grf, self.pub_clock, self.pub_diag):
            pub.wait_for_all_acked(Duration(seconds=2.0))
        print_report("SIM_SUMMARY", self.summary())
        self.get_logger().info(f"done: {self.summary()}")
        self.done.set_result(code)


def main(args=None) -> int:
    from stack_common.node_main import run_node

    return run_node(SimNode, args)


if __name__ == "__main__":
    sys.exit(main())
