"""sim_node: the simulated leg on the treadmill, a thin skin over PlantSimulator.

Publishes sample k (/joint_states, /grf, /clock, all stamped t_k = k / rate) and
integrates one period with the command held (zero-order hold), as the offline loop
of :mod:`prosthesis_core.closed_loop` does:

* ``lockstep`` (default): sample k+1 is published only after the command answering
  sample k has arrived, so a run equals ``tuner evaluate`` sample for sample;
* ``realtime``: a 1 kHz wall-clock loop applies the newest command, like a rig, and
  counts missed periods, late commands and the state→command latency.

The latency statistics are the loop's, samples 1 on: sample 0 waits for the controller
to come up (``first_answer_ms`` reports that hand-shake on its own).
"""

from __future__ import annotations

import json
import math
import sys
import threading
import time
from collections import deque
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
from stack_common.conversions import (
    MessageRejected,
    clock_cdr,
    command_from_cdr,
    controller_state_time_from_cdr,
    grf_cdr,
    joint_state_cdr,
    stamp_for_sample,
)
from stack_common.diagnostics import (
    ERROR,
    OK,
    WARN,
    LatencyStats,
    RateMeter,
    RejectCounter,
    SentStates,
    diagnostic_array,
)
from stack_common.parameters import (
    CLOCK_EVERY,
    FIFO_PRIORITY,
    WAIT_FOR_SUBSCRIBERS,
    WAIT_TIMEOUT_S,
    Spec,
    declare,
    integer_at_least,
)
from stack_common.plant_endpoints import CLOCK_EVERY_DEFAULT, create_plant_publishers, publishes_clock
from stack_common.ros_time import DISCOVERY_SETTLE_S, matched, set_fifo_priority, steady_clock

MODES = ("lockstep", "realtime")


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

    @property
    def rate_hz(self) -> float:
        return self.settings.rate_hz


class SimNode(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__(c.SIM_NODE, **c.with_own_clock(kwargs))
        self.config = SimConfig(declare(self, SIM_SPECS))
        cfg = self.config
        self.plant = PlantSimulator(cfg.plant_leg, cfg.treadmill,
                                    PlantConfig(cfg.rate_hz, cfg.settings.substeps), cfg.x0)
        self.done = Future()
        self.exit_code = 0
        self.k = 0
        self.effort = np.zeros(3)  # applied over the period that ended at sample k
        self.started = False
        self.finished = False
        self.rejects = RejectCounter(self.get_logger().warning)
        self.latency = LatencyStats()
        self.steps = RateMeter()
        self.missed_periods = 0
        self.max_tick_lateness = 0.0  # realtime: the loop's worst wake-up (s)
        self.first_answer_s = None  # sample 0 published → its answer (the start-up hand-shake)
        self.late_commands = 0
        self.commands_received = 0
        self._sent_at: deque[tuple[int, float]] = deque()
        self._newest_command = np.zeros(3)
        self._sent_states = SentStates()  # realtime: paired with /controller/state
        self._last_command_time = 0.0
        self.answered_k = -1
        self._lock = threading.Lock()
        self._t_start = 0.0
        self._trial_clock_running = False
        self._t_end = None
        self._wait_started = time.monotonic()
        self._rt_thread_started = False
        self._matched_at = None

        self.pub_state, self.pub_grf, self.pub_clock, self.pub_diag = create_plant_publishers(self)
        # Serialized in and out (stack_contract.cdr), off rclpy's message conversion.
        self.sub_cmd = self.create_subscription(Float64MultiArray, c.COMMANDS, self._on_command,
                                                c.COMMAND_QOS, raw=True)
        if cfg.mode == "realtime":
            # The command has no stamp; /controller/state (t_s) says which sample it answered.
            self.create_subscription(Float64MultiArray, c.CONTROLLER_STATE, self._on_controller_state,
                                     c.CONTROLLER_STATE_QOS, raw=True)
        clock = steady_clock()
        self._start_timer = self.create_timer(0.005, self._try_start, clock=clock)
        self.create_timer(0.5, self._publish_diagnostics, clock=clock)
        self.get_logger().info(
            f"{cfg.mode}, {cfg.rate_hz:g} Hz, {cfg.settings.substeps} RK4 sub-steps, scale "
            f"{cfg.settings.scale:g}, " + (f"{cfg.n_samples} samples" if cfg.n_samples else "until stopped"))

    # --- start-up: wait until the readers are matched, so sample 0 is not lost ----------
    def _try_start(self) -> None:
        if self.started:
            return
        need = self.config.wait_for_subscribers
        ready = matched({"state": self.pub_state, "grf": self.pub_grf, "clock": self.pub_clock},
                        {"state": need, "grf": need, "clock": max(need - 1, 0)}) \
            and matched({"cmd": self.sub_cmd}, {"cmd": 1 if need else 0})
        if ready and need and self._matched_at is None:
            self._matched_at = time.monotonic()  # let the readers' side of discovery settle too
        if ready and need and time.monotonic() - self._matched_at < DISCOVERY_SETTLE_S:
            return
        if not ready:
            if time.monotonic() - self._wait_started > self.config.wait_timeout_s:
                self.get_logger().error(
                    f"no controller after {self.config.wait_timeout_s:g} s: /joint_states has "
                    f"{self.pub_state.get_subscription_count()} reader(s), need {need}; "
                    f"/effort_controller/commands has {self.sub_cmd.get_publisher_count()} writer(s)")
                self._finish(1)
            return
        self._start_timer.cancel()
        self.started = True
        self._t_start = time.perf_counter()
        set_fifo_priority(self.config.fifo_priority, self.get_logger().warning, whole_process=True)
        # Sample 0 waits for its answer in both modes; realtime then runs on the wall clock.
        self._publish_sample()

    def _publish_sample(self) -> None:
        k, rate = self.k, self.config.rate_hz
        self.pub_grf.publish(grf_cdr(k, rate, self.plant.grf[0], self.plant.grf[1]))
        with self._lock:
            sent = time.perf_counter()
            if self.config.mode == "lockstep":
                self._sent_at.append((k, sent))
            else:
                self._sent_states.published(k, sent)
        self.pub_state.publish(joint_state_cdr(k, rate, self.plant.state, self.effort))
        if publishes_clock(k, self.config.clock_every, self.config.n_samples):
            self.pub_clock.publish(clock_cdr(k, rate))

    def _advance(self, effort: np.ndarray) -> None:
        """Integrate one period with ``effort`` held: sample k → k + 1 (Eq. 1, RK4)."""
        self.plant.step(effort)
        self.effort = effort
        self.k += 1
        self.steps.tick()

    def _run_complete(self) -> bool:
        return self.config.n_samples is not None and self.k >= self.config.n_samples

    # --- commands -------------------------------------------------------------------
    def _on_command(self, data: bytes) -> None:
        now = time.perf_counter()
        try:
            effort = command_from_cdr(data)
        except MessageRejected as exc:
            self.rejects.reject(exc.reason, exc.detail + " (zero effort applied instead)")
            effort = np.zeros(3)
        with self._lock:
            if self.started and not self._trial_clock_running:
                self._trial_clock_running = True
                # The trial's wall clock starts with the answer to sample 0, as the rig's does:
                # a slow discovery at start-up is not part of the real-time factor.
                self._t_start = now
            if self.config.mode == "lockstep" and self._sent_at:  # one command per state
                k, sent = self._sent_at.popleft()
                self._add_latency(k, now - sent)
            self.commands_received += 1
            self._last_command_time = now
            self._newest_command = effort
        if not self.started or self.finished:
            return
        if self.config.mode == "realtime":
            if not self._rt_thread_started:  # the controller is up: start the 1 kHz loop
                self._rt_thread_started = True
                self.get_logger().info("sample 0 answered: the 1 kHz loop starts")
                threading.Thread(target=self._realtime_loop, name="plant_1kHz", daemon=True).start()
            return
        self._advance(effort)
        if self._run_complete():
            self._finish(0)
        else:
            self._publish_sample()

    # --- realtime -------------------------------------------------------------------------
    def _on_controller_state(self, data: bytes) -> None:
        """Latency of sample k: its state published → the command that answered it arrived."""
        t_s = controller_state_time_from_cdr(data)
        if t_s is None:
            return
        k = int(round(t_s * self.config.rate_hz))
        with self._lock:
            latency = self._sent_states.answered(k, self._last_command_time)
            if latency is not None:
                self._add_latency(k, latency)
                self.answered_k = max(self.answered_k, k)

    def _add_latency(self, k: int, seconds: float) -> None:
        if k == 0:
            self.first_answer_s = seconds
        else:
            self.latency.add(seconds)

    def _realtime_loop(self) -> None:
        period = 1.0 / self.config.rate_hz
        self._commands_at_last_tick = 0
        set_fifo_priority(self.config.fifo_priority, self.get_logger().warning, whole_process=True)
        deadline = time.perf_counter()  # sample 0 is answered: step now
        while not self.finished:
            now = time.perf_counter()
            if deadline - now > 0:
                time.sleep(deadline - now)
                now = time.perf_counter()
            late = now - deadline
            self.max_tick_lateness = max(self.max_tick_lateness, late)
            if late > 50 * period:
                # The schedule is lost (the machine stalled, or the process was stopped):
                # the periods that went by are skipped, not replayed, and each is a miss.
                self.missed_periods += int(late / period)
                deadline = now
            elif late > period:
                self.missed_periods += 1
            with self._lock:
                answered = self.commands_received > self._commands_at_last_tick
                self._commands_at_last_tick = self.commands_received
                effort = self._newest_command.copy()
            if not answered:
                self.late_commands += 1
            self._advance(effort)
            if self._run_complete():
                self._finish(0)
                return
            self._publish_sample()
            deadline += period

    # --- reports --------------------------------------------------------------------------
    def summary(self) -> dict:
        wall = (self._t_end or time.perf_counter()) - self._t_start if self.started else 0.0
        sim_time = self.k / self.config.rate_hz
        return {"node": c.SIM_NODE, "mode": self.config.mode, "steps": self.k,
                "sim_time_s": sim_time, "wall_time_s": wall,
                "real_time_factor": sim_time / wall if wall > 0 else float("nan"),
                "missed_periods": self.missed_periods, "late_commands": self.late_commands,
                "max_tick_lateness_us": self.max_tick_lateness * 1e6,
                "first_answer_ms": None if self.first_answer_s is None else self.first_answer_s * 1e3,
                "rejected": dict(self.rejects.counts), **self.latency.percentiles_us()}

    def _publish_diagnostics(self, final: bool = False) -> None:
        s = self.summary()
        level = OK
        if self.rejects.total or self.missed_periods or self.late_commands:
            level = WARN
        if self.exit_code:
            level = ERROR
        state = "finished" if self.finished else ("running" if self.started else "waiting for the controller")
        values = {"mode": s["mode"], "steps": s["steps"], "sim_time_s": f"{s['sim_time_s']:.6f}",
                  "wall_time_s": f"{s['wall_time_s']:.6f}", "step_rate_hz": f"{self.steps.rate():.1f}",
                  "real_time_factor": f"{s['real_time_factor']:.4f}",
                  "missed_periods": s["missed_periods"], "late_commands": s["late_commands"],
                  "max_tick_lateness_us": f"{s['max_tick_lateness_us']:.1f}",
                  "first_answer_ms": "" if s["first_answer_ms"] is None else f"{s['first_answer_ms']:.3f}",
                  **self.latency.values("state_to_command_latency"), **self.rejects.values(),
                  "final": str(final).lower()}
        self.pub_diag.publish(diagnostic_array(stamp_for_sample(self.k, self.config.rate_hz),
                                               c.SIM_NODE, level, state, values))

    def _finish(self, code: int) -> None:
        if self.finished:
            return
        self.finished = True
        self.exit_code = code
        self._t_end = time.perf_counter()
        self._publish_diagnostics(final=True)
        # Every reader (the recorder above all) has the last samples before we go.
        from rclpy.duration import Duration

        for pub in (self.pub_state, self.pub_grf, self.pub_clock, self.pub_diag):
            pub.wait_for_all_acked(Duration(seconds=2.0))
        print("SIM_SUMMARY " + json.dumps(self.summary()), flush=True)
        self.get_logger().info(f"done: {self.summary()}")
        self.done.set_result(code)


def main(args=None) -> int:
    from stack_common.node_main import run_node

    return run_node(SimNode, args)


if __name__ == "__main__":
    sys.exit(main())
