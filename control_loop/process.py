"""The real-time loop process: sim_node and controller_node in one process, the critical
path (state k → control law → command k) in one thread of its own.

    python -m control_loop [--sim NAME=VALUE ...] [--controller NAME=VALUE ...]
                           [--switch-interval-us N] [--observers thread|inline]
                           [--observer-priority below|normal] [--profile FILE.npz]
                           --ros-args --params-file FILE ...

Both nodes keep their names, parameters (``--sim mode=realtime`` sets sim_node's,
``--controller NAME=VALUE`` and the ``--params-file`` the controller's; a value is read
as YAML, as ``-p`` reads it; these win over the file; not ``NAME:=VALUE``, which rcl takes
for a remap rule and removes from the arguments) and topics: /joint_states, /grf,
/clock and /diagnostics from the sim, /effort_controller/commands, /controller/state and
/diagnostics from the controller, on the contract of ros2_ws/INTERFACES.md, so the
recorder, the reference node and the analysis are unchanged. What changes is the path
between them: no topic, no process hop (:mod:`control_loop.loop`).

Threads (docs/ros_stack.md has the measurements behind each choice):

* ``control_loop``: the loop, SCHED_FIFO at the sim's ``fifo_priority`` where the process
  may (a refusal is one warning line and the loop runs at normal priority);
* ``observers``: publishes what the loop hands over, SCHED_FIFO one below the loop
  (``--observer-priority``): a thread holding the GIL must not be descheduled by the
  machine's other processes while the loop waits for it;
* the main thread: the executor (the /reference intake into the loop's window, the
  diagnostics timers, parameter services), at normal priority;
* Python hands the GIL to a waiting thread after ``sys.getswitchinterval()``; the
  process sets it to ``--switch-interval-us`` (default below), so a loop tick that wakes
  while another thread runs Python waits that long at most.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args

from controller_node.composed import LoopController
from controller_node.node import ControllerNode
from sim_node.node import SIM_OVERRUN, SimNode
from stack_common.gc_policy import freeze_startup_heap
from stack_common.handover import ObserverOutbox
from stack_common.node_main import _StopSignals, die_with_parent, flush_publishers, make_executor
from stack_common.plant_run import START, TIMED_OUT
from stack_common.ros_time import set_fifo_priority, steady_clock
from stack_common.rt_thread import name_this_thread

from .loop import PROFILE_POINTS, ControlLoop

SWITCH_INTERVAL_US = 200
OBSERVER_LAYOUTS = ("thread", "inline")
OBSERVER_PRIORITIES = ("below", "normal")


def assignment(text: str) -> tuple[str, object]:
    """``NAME=VALUE`` (the value read as YAML, as rcl reads ``-p``) for a node's parameter."""
    import yaml

    name, sep, value = text.partition("=")
    if not sep or not name or any(ch.isspace() or ch == ":" for ch in name):
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE (a parameter name, no ':'), got {text!r}")
    try:
        return name, yaml.safe_load(value)
    except yaml.YAMLError as exc:
        raise argparse.ArgumentTypeError(f"{name}: the value {value!r} is not YAML ({exc})") from None


def overrides(pairs) -> list[Parameter]:
    return [Parameter(name, value=value) for name, value in pairs]


def parse_options(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m control_loop", description=__doc__.splitlines()[0])
    parser.add_argument("--sim", type=assignment, action="append", default=[], metavar="NAME=VALUE",
                        help="a sim_node parameter (repeatable)")
    parser.add_argument("--controller", type=assignment, action="append", default=[],
                        metavar="NAME=VALUE", help="a controller_node parameter (repeatable)")
    parser.add_argument("--switch-interval-us", type=int, default=SWITCH_INTERVAL_US,
                        help=f"sys.setswitchinterval for the process, µs (default {SWITCH_INTERVAL_US})")
    parser.add_argument("--observers", choices=OBSERVER_LAYOUTS, default="thread",
                        help="realtime: publish for observers from a thread of their own (default), "
                             "or inline in the loop thread after each tick")
    parser.add_argument("--observer-priority", choices=OBSERVER_PRIORITIES, default="below",
                        help="the observers' thread: SCHED_FIFO one below the loop (default), or normal")
    parser.add_argument("--executor-priority", choices=OBSERVER_PRIORITIES, default="below",
                        help="the executor's thread (reference intake, diagnostics, parameters): "
                             "SCHED_FIFO one below the loop (default), or normal")
    parser.add_argument("--publication", choices=("synchronous", "asynchronous"), default=None,
                        help="Fast DDS's publication mode in this process (default: the environment's)")
    parser.add_argument("--profile", type=Path, default=None,
                        help="write each tick's timestamps (control_loop.loop.PROFILE_POINTS) to this .npz")
    args = parser.parse_args(argv)
    if not 1 <= args.switch_interval_us <= 100_000:
        parser.error(f"--switch-interval-us must be in 1..100000, got {args.switch_interval_us}")
    return args


class ComposedLoop:
    """Wires the two nodes to one :class:`ControlLoop` and runs it in its thread."""

    def __init__(self, sim: SimNode, controller: ControllerNode, options: argparse.Namespace) -> None:
        self.sim = sim
        self.controller = controller
        self.options = options
        self.realtime = sim.config.mode == "realtime"
        self.priority = sim.config.fifo_priority
        self.loop_priority = "normal"
        self.stopping = False
        self._started = False
        inline = not self.realtime or options.observers == "inline"
        self.outbox = ObserverOutbox(synchronous=inline, ack_every=250 if not self.realtime else 0,
                                     wait_for_acks=self._wait_for_acks, on_error=self._observer_failed)
        log = self._log_off_the_loop
        sim.run.log_with(log)
        controller.counters.log_with(log)
        self.loop = ControlLoop(
            sim.session,
            LoopController(controller.session, controller.counters, controller.references,
                           controller.parameter_sets, should_stop=lambda: self.stopping),
            self.outbox, self._publish_sample, controller.publish_answer,
            realtime=self.realtime, rate_hz=sim.config.rate_hz, overrun=SIM_OVERRUN)
        if options.profile is not None:
            self.loop.record_profile(sim.config.n_samples or 600_000)
        self.loop.on_realtime_start = lambda: self._log_off_the_loop_info(
            "sample 0 answered: the 1 kHz loop starts")
        sim.run.extra.update({"topology": "composed"})
        self._start_timer = sim.create_timer(0.005, self._try_start, clock=steady_clock())
        self.thread = threading.Thread(target=self._run, name="control_loop", daemon=True)
        sim.composed_loop = self  # the plant node knows what drives it (tests reach the loop so)
        self.executor_tid = threading.get_native_id()  # built on the thread that spins

    # --- observers ---------------------------------------------------------------------------
    def _publish_sample(self, sample) -> None:
        for pub, data in self.sim.sample_messages(sample):
            pub.publish(data)

    def _log_off_the_loop(self, text: str) -> None:
        # A log line is a /rosout publish too: never on the loop's thread in realtime.
        self.outbox.put(self._warn, text)

    def _log_off_the_loop_info(self, text: str) -> None:
        self.outbox.put(self._info, text)

    # One call site per severity: rclpy keys a logger's severity by its caller and refuses
    # another from the same line (the outbox's one call for every item raised ValueError, so
    # every warning after the first info line was lost).
    def _warn(self, text: str) -> None:
        self.sim.get_logger().warning(text)

    def _info(self, text: str) -> None:
        self.sim.get_logger().info(text)

    def _observer_failed(self, exc: Exception) -> None:
        self.sim.get_logger().error(f"publishing for observers failed: {exc!r}",
                                    throttle_duration_sec=1.0)

    def _wait_for_acks(self) -> None:
        """Lockstep: every reader has what was published (a writer's history never overwrites
        a sample the recorder has not received). Holds the GIL: never in realtime."""
        from rclpy.duration import Duration

        for node in (self.sim, self.controller):
            for pub in (node.pub_state, node.pub_cmd) if node is self.controller else \
                    (node.pub_state, node.pub_grf, node.pub_clock):
                pub.wait_for_all_acked(Duration(seconds=2.0))

    # --- start-up -----------------------------------------------------------------------------
    @property
    def started(self) -> bool:
        return self._started

    def _try_start(self) -> None:
        if self._started:
            return
        verdict = self.sim.start_verdict()
        if verdict == TIMED_OUT:
            self._start_timer.cancel()
            self.sim.finish(1)
            return
        if verdict != START or not self.controller.is_ready():
            return
        self._start_timer.cancel()
        self._started = True
        self.sim.get_logger().info("readers matched: the loop starts (sample 0 waits for its reference)")
        self.thread.start()

    # --- the loop thread ----------------------------------------------------------------------
    def _run(self) -> None:
        name_this_thread("control_loop")
        if self.priority > 0 and set_fifo_priority(self.priority, self.sim.get_logger().warning):
            self.loop_priority = f"SCHED_FIFO {self.priority}"
        self.sim.run.extra["loop_priority"] = self.loop_priority
        observer_priority = self.priority - 1 if (self.options.observer_priority == "below"
                                                  and self.loop_priority != "normal") else 0
        def observer_thread_starts() -> None:
            name_this_thread("observers")
            set_fifo_priority(observer_priority, lambda _text: None)

        self.outbox.start(on_start=observer_thread_starts)
        if self.options.executor_priority == "below" and self.loop_priority != "normal" and self.priority > 1:
            try:
                os.sched_setscheduler(self.executor_tid, os.SCHED_FIFO, os.sched_param(self.priority - 1))
            except OSError as exc:
                self.sim.get_logger().warning(f"the executor's thread stays at normal priority ({exc})")
        code = 0
        try:
            self.loop.run(should_stop=lambda: self.stopping)
            if self.sim.session.left_bounds is not None:  # the leg ran away: the trial ended there
                self.sim.left_bounds(self.sim.session.left_bounds)
                code = 1
        except Exception as exc:  # noqa: BLE001 - the process must end, and say why
            self.sim.get_logger().error(f"the loop failed: {exc!r}")
            code = 1
        finally:
            self.stopping = True
            if not self.outbox.close():
                self.sim.get_logger().warning("observers' thread did not drain in time")
            self.sim.run.extra["observer_drops"] = self.outbox.dropped
            self.sim.run.extra["observer_max_backlog"] = self.outbox.max_backlog
            self.sim.run.extra["observer_busy_s"] = round(self.outbox.busy_s, 3)
            if self.options.profile is not None and self.loop.profile is not None:
                np.savez(self.options.profile, points=np.array(PROFILE_POINTS),
                         ticks=self.loop.profiled_ticks())
            self.controller.report_final()  # the run's whole record, before the plant's last word
            self.sim.finish(code)


def main(args=None) -> int:
    argv = sys.argv if args is None else args
    options = parse_options(remove_ros_args(argv)[1:])
    stop = _StopSignals()
    die_with_parent()
    if options.publication is not None:
        os.environ["RMW_FASTRTPS_PUBLICATION_MODE"] = options.publication.upper()
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    sys.setswitchinterval(options.switch_interval_us * 1e-6)
    sim = controller = composed = None
    code = 0
    try:
        try:
            controller = ControllerNode(composed=True, parameter_overrides=overrides(options.controller))
            sim = SimNode(composed=True, parameter_overrides=overrides(options.sim))
            composed = ComposedLoop(sim, controller, options)
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        executor = make_executor()
        executor.add_node(sim)
        executor.add_node(controller)
        freeze_startup_heap()
        while not sim.done.done() and not stop.received:
            executor.spin_until_future_complete(sim.done, timeout_sec=0.1)
        if not sim.done.done():  # a signal: the loop stops after its tick, the run is finalised
            composed.stopping = True
            if not composed.started:
                sim.finish(0)
            deadline = time.monotonic() + 5.0
            while not sim.done.done() and time.monotonic() < deadline:
                executor.spin_until_future_complete(sim.done, timeout_sec=0.1)
        code = sim.exit_code
    except (KeyboardInterrupt, ExternalShutdownException):
        code = sim.exit_code if sim is not None else 0
    finally:
        for node in (sim, controller):
            if node is not None:
                flush_publishers(node)
                node.destroy_node()
        rclpy.try_shutdown()
    return code
