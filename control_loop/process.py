"""The real-time loop process: a plant node and controller_node in one process, the
critical path (state k → control law → command k) in one thread of its own.

    python -m control_loop [--plant sim|hardware] [--sim NAME=VALUE ... | --bridge NAME=VALUE ...]
                           [--controller NAME=VALUE ...]
                           [--switch-interval-us N] [--observers thread|inline]
                           [--observer-priority below|normal] [--executor-priority below|normal]
                           [--dds-priority below|normal] [--beat on|off] [--profile FILE.npz]
                           [--loop-cpu N]
                           --ros-args --params-file FILE ...

The plant is sim_node (``--plant sim``, the default: :class:`ComposedLoop`) or the
hardware bridge in front of a rig (``--plant hardware``: :class:`ComposedBridge`, as
ros2_control's read() → update() → write() in one real-time thread: the rig's state k,
the controller's answer, the bridge's safety layer, the command datagram to the rig).
Both nodes keep their names, parameters (``--sim mode=realtime`` sets sim_node's,
``--bridge rig_port=5005`` the bridge's, ``--controller NAME=VALUE`` and the
``--params-file`` the controller's; a value is read as YAML, as ``-p`` reads it; these
win over the file; not ``NAME:=VALUE``, which rcl takes for a remap rule and removes from
the arguments) and topics: /joint_states, /grf, /clock and /diagnostics from the plant,
/effort_controller/commands, /controller/state and /diagnostics from the controller, on
the contract of ros2_ws/INTERFACES.md, so the recorder, the reference node and the
analysis are unchanged. What changes is the path between them: no topic, no process hop
(:mod:`control_loop.loop`; the bridge's UDP thread, :mod:`hardware_bridge.node`).

Threads (docs/ros_stack.md has the measurements behind each choice):

* ``control_loop`` (the sim's fixed-rate loop) or ``rig_loop`` (the bridge's UDP thread,
  paced by the rig's states): the loop, SCHED_FIFO at the plant's ``fifo_priority`` where
  the process may (a refusal is one warning line and the loop runs at normal priority);
  it publishes /clock itself (every ``clock_every`` samples, :meth:`Composition.pace`):
  the reference node follows the clock, so the loop's references never wait behind the
  observers;
* ``--loop-cpu N``: the loop thread alone on CPU N, this process's other threads (the
  main thread first, so Fast DDS's inherit it; the observers' as it starts) on the other
  CPUs it may run on; launch.sh puts the stack's other processes there too, so the loop
  never waits for a CPU behind them;
* ``observers``: publishes what the loop hands over, SCHED_FIFO one below the loop
  (``--observer-priority``): a thread holding the GIL must not be descheduled by the
  machine's other processes while the loop waits for it;
* the main thread: the executor (the /reference intake into the loop's window, the
  diagnostics timers, parameter services), SCHED_FIFO one below the loop
  (``--executor-priority``);
* Fast DDS's threads but its flow controller's (the receivers, the timed events):
  SCHED_FIFO one below the loop (``--dds-priority``,
  :func:`stack_common.ros_time.set_fastdds_priority`): rclpy keeps the GIL through a
  publish or a take, and one that waits for a lock such a thread holds must not wait
  behind the other processes on its CPU while the loop waits for the GIL;
* Python hands the GIL to a waiting thread after ``sys.getswitchinterval()``; the
  process sets it to ``--switch-interval-us`` (default below), so a loop tick that wakes
  while another thread runs Python waits that long at most;
* realtime, the loop beats after each command (``--beat``,
  :class:`stack_common.handover.CommandBeat`): the executor's timed work waits for the
  next beat before it runs, and the observers' thread holds an item that would start as
  the next state is due, so their share of the GIL falls where the loop needs none.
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
from rclpy.utilities import remove_ros_args

from controller_node.composed import LoopController
from controller_node.node import ControllerNode
from hardware_bridge.node import HardwareBridge
from hardware_bridge.profile import StampedBeat
from sim_node.node import SIM_OVERRUN, SimNode
from stack_common import cpu_pin
from stack_common.gc_policy import freeze_startup_heap
from stack_common.handover import NO_BEAT, CommandBeat, NoBeat, ObserverOutbox
from stack_common.node_main import _StopSignals, die_with_parent, flush_publishers, join_ros, make_executor
from stack_common.plant_endpoints import clock_message
from stack_common.plant_run import START, TIMED_OUT
from stack_common.ros_time import set_fastdds_priority, set_fifo_priority, steady_clock
from stack_common.rt_thread import name_this_thread

from .loop import PROFILE_POINTS, ControlLoop

SWITCH_INTERVAL_US = 200
PROFILE_UNBOUNDED_SAMPLES = 600_000  # --profile of a run without a duration: its first 10 minutes
OBSERVER_LAYOUTS = ("thread", "inline")
OBSERVER_PRIORITIES = ("below", "normal")
BEAT_CHOICES = ("on", "off")


def command_beat(options: argparse.Namespace, *, realtime: bool, rate_hz: float) -> CommandBeat | NoBeat:
    """The beat the composed process's other threads start their work on: realtime with
    ``--beat on`` (the default), the loop's commands; otherwise none (their work runs at once)."""
    return CommandBeat(1.0 / rate_hz) if realtime and options.beat == "on" else NO_BEAT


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


PLANTS = ("sim", "hardware")


def parse_options(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m control_loop", description=__doc__.splitlines()[0])
    parser.add_argument("--plant", choices=PLANTS, default="sim",
                        help="sim_node (default), or the hardware bridge in front of a rig")
    parser.add_argument("--sim", type=assignment, action="append", default=[], metavar="NAME=VALUE",
                        help="a sim_node parameter (repeatable; --plant sim)")
    parser.add_argument("--bridge", type=assignment, action="append", default=[], metavar="NAME=VALUE",
                        help="a hardware_bridge parameter (repeatable; --plant hardware)")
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
    parser.add_argument("--dds-priority", choices=OBSERVER_PRIORITIES, default="below",
                        help="Fast DDS's threads but its flow controller's (receivers, timed events): "
                             "SCHED_FIFO one below the loop (default), or normal")
    parser.add_argument("--beat", choices=BEAT_CHOICES, default="on",
                        help="realtime: the executor's timed work (reference intake, diagnostics) and "
                             "the observers' items start on the loop's command beat (default), or "
                             "whenever their timers and the outbox bring them")
    parser.add_argument("--publication", choices=("synchronous", "asynchronous"), default=None,
                        help="Fast DDS's publication mode in this process (default: the environment's)")
    parser.add_argument("--profile", type=Path, default=None,
                        help="write each tick's timestamps to this .npz (the sim: control_loop.loop."
                             "PROFILE_POINTS; the bridge: hardware_bridge.profile.POINTS)")
    parser.add_argument("--loop-cpu", default=None, metavar="N",
                        help="the loop thread on CPU N, every other thread of the process on the "
                             "others it may run on (default: not pinned)")
    args = parser.parse_args(argv)
    args.rest_cpus = None
    if args.loop_cpu is not None:
        if not args.loop_cpu.isdigit():
            parser.error(f"--loop-cpu must be a CPU number, got {args.loop_cpu!r}")
        try:
            args.loop_cpu, args.rest_cpus = cpu_pin.split(int(args.loop_cpu), cpu_pin.allowed_cpus())
        except ValueError as exc:
            parser.error(f"--loop-cpu: {exc}")
    if not 1 <= args.switch_interval_us <= 100_000:
        parser.error(f"--switch-interval-us must be in 1..100000, got {args.switch_interval_us}")
    if args.plant == "hardware" and args.sim:
        parser.error("--sim sets sim_node's parameters: with --plant hardware the plant is the bridge "
                     "(--bridge NAME=VALUE)")
    if args.plant == "sim" and args.bridge:
        parser.error("--bridge sets the hardware bridge's parameters: it needs --plant hardware")
    return args


class Composition:
    """What a composed process shares, whatever its plant: the controller's part of each
    tick (:class:`LoopController`), the observers' outbox and the log lines sent through it,
    the threads' priorities, the start gate's controller half, and the end.

    ``plant``: the plant node (its logger); ``extra``: its summary entries, where the
    composition says how it ran (topology, priorities, observer drops)."""

    loop_name = "control_loop"

    def __init__(self, plant, controller: ControllerNode, options: argparse.Namespace, *, realtime: bool,
                 priority: int, extra: dict) -> None:
        self.plant_node = plant
        self.controller = controller
        self.options = options
        self.realtime = realtime
        self.priority = priority
        self.extra = extra
        self.loop_priority = "normal"
        self.stopping = False
        self._finished_observing = False
        inline = not realtime or options.observers == "inline"
        self.clock_on_loop = not inline  # pace(): the loop publishes /clock itself
        self.outbox = ObserverOutbox(synchronous=inline, ack_every=250 if not realtime else 0,
                                     wait_for_acks=self._wait_for_acks, on_error=self._observer_failed)
        self.loop_controller = LoopController(controller.session, controller.counters, controller.references,
                                              controller.parameter_sets, should_stop=lambda: self.stopping)
        self.loop_controller.start_lookahead = controller.start_lookahead
        controller.counters.log_with(self._log_off_the_loop)
        # Realtime, the executor's timed work (the reference intake, the diagnostics) starts
        # right after a command, and an observer's item not as a state is due: the loop
        # beats in pace().
        self.beat = command_beat(options, realtime=realtime, rate_hz=plant.config.rate_hz)
        plant.command_beat = controller.command_beat = self.beat
        extra["topology"] = "composed"
        self.executor_tid = threading.get_native_id()  # built on the thread that spins

    def log_lookahead(self, what: str) -> None:
        """``what`` happened after the start-up wait for the references (LoopController.lookahead_ready)."""
        lc = self.loop_controller
        self._log_off_the_loop_info(f"{what} (after {lc.lookahead_waited_s * 1e3:.1f} ms for the references "
                                    f"to sample {lc.start_lookahead} ahead)")
        if not lc.lookahead_in_time:
            self._log_off_the_loop(
                f"the references did not reach {lc.start_lookahead} samples ahead within startup_timeout_s "
                f"({lc.session.startup_timeout_s:g} s; newest {lc.references.newest}): the loop runs, a "
                f"sample without its reference is counted missing_reference (start_lookahead above the "
                f"reference node's lookahead?)")

    # --- observers ---------------------------------------------------------------------------
    def _log_off_the_loop(self, text: str) -> None:
        # A log line is a /rosout publish too: never on the loop's thread in realtime.
        self.outbox.put_report(self._warn, text)

    def _log_off_the_loop_info(self, text: str) -> None:
        self.outbox.put_report(self._info, text)

    # One call site per severity: rclpy keys a logger's severity by its caller and refuses
    # another from the same line (the outbox's one call for every item raised ValueError, so
    # every warning after the first info line was lost).
    def _warn(self, text: str) -> None:
        self.plant_node.get_logger().warning(text)

    def _info(self, text: str) -> None:
        self.plant_node.get_logger().info(text)

    def publish_sample(self, sample) -> None:
        """The observers' part of sample k (their thread, or inline): /grf, /joint_states, and
        /clock unless the loop publishes it (:meth:`pace`)."""
        for pub, data in self.plant_node.sample_messages(sample, with_clock=not self.clock_on_loop):
            pub.publish(data)

    def pace(self, k: int) -> None:
        """On the loop's thread, after the command: the beat the executor's timed work and
        the observers' items start on (:class:`stack_common.handover.CommandBeat`), and
        sample k's /clock when the observers publish from a thread of their own.

        The clock paces the reference node, whose references the loop needs; behind the
        observers' backlog (up to the outbox's capacity: half a second and more on a loaded
        machine) it would leave the loop without its look-ahead, and the samples without
        their references. One message every ``clock_every`` samples; a failure goes to the
        observers' log, the loop goes on."""
        self.beat.beat()
        if not self.clock_on_loop:
            return
        cfg = self.plant_node.config
        tick = clock_message(self.plant_node.pub_clock, k, cfg.rate_hz, cfg.clock_every, cfg.n_samples)
        if tick is not None:
            try:
                tick[0].publish(tick[1])
            except Exception as exc:  # noqa: BLE001 - a monitoring topic must not stop the loop
                self.outbox.put_report(self._observer_failed, exc)

    def _observer_failed(self, exc: Exception) -> None:
        self.plant_node.get_logger().error(f"publishing for observers failed: {exc!r}",
                                           throttle_duration_sec=1.0)

    def _wait_for_acks(self) -> None:
        """Lockstep: every reader has what was published (the sim's; never in realtime)."""

    # --- the loop thread ----------------------------------------------------------------------
    def loop_thread_starts(self) -> None:
        """First thing in the loop's thread: its name, its CPU (``--loop-cpu``) and
        SCHED_FIFO, the observers' thread one below it on the other CPUs, the executor's
        thread and Fast DDS's likewise (``--observer-priority``, ``--executor-priority``,
        ``--dds-priority``)."""
        name_this_thread(self.loop_name)
        rest_cpus = self.options.rest_cpus
        if rest_cpus is not None:
            cpu_pin.pin_this_thread({self.options.loop_cpu})
            self.extra["loop_cpu"] = self.options.loop_cpu
        if self.priority > 0 and set_fifo_priority(self.priority, self.plant_node.get_logger().warning):
            self.loop_priority = f"SCHED_FIFO {self.priority}"
        self.extra["loop_priority"] = self.loop_priority
        below = self.priority - 1 if self.loop_priority != "normal" else 0  # 0: nothing to set
        observer_priority = below if self.options.observer_priority == "below" else 0

        def observer_thread_starts() -> None:
            name_this_thread("observers")
            if rest_cpus is not None:  # started by the loop's thread: not on the loop's CPU
                cpu_pin.pin_this_thread(rest_cpus)
            set_fifo_priority(observer_priority, lambda _text: None)

        self.outbox.start(on_start=observer_thread_starts, beat=self.beat)
        if self.options.executor_priority == "below" and below > 0:
            try:
                os.sched_setscheduler(self.executor_tid, os.SCHED_FIFO, os.sched_param(below))
            except OSError as exc:
                self.plant_node.get_logger().warning(
                    f"the executor's thread stays at normal priority ({exc})")
        if self.options.dds_priority == "below" and below > 0 and set_fastdds_priority(
                below, self.plant_node.get_logger().warning):
            self.extra["fastdds_priority"] = f"SCHED_FIFO {below}"
        else:
            self.extra["fastdds_priority"] = "normal"

    def finishing(self) -> None:
        """The loop is over: what it handed over published (its counters in the summary),
        then the controller's last report, before the plant's last word (once)."""
        if self._finished_observing:
            return
        self._finished_observing = True
        self.stopping = True
        if not self.outbox.close():
            self.plant_node.get_logger().warning("observers' thread did not drain in time")
        self.extra["observer_drops"] = self.outbox.dropped
        self.extra["observer_report_drops"] = self.outbox.dropped_reports
        self.extra["observer_max_backlog"] = self.outbox.max_backlog
        self.extra["observer_busy_s"] = round(self.outbox.busy_s, 3)
        self.extra["beat_waits"] = self.beat.waited
        self.extra["beat_timeouts"] = self.beat.timed_out
        self.controller.report_final()  # the run's whole record, before the plant's last word


class ComposedLoop(Composition):
    """sim_node and the controller wired to one :class:`ControlLoop`, run in its thread."""

    def __init__(self, sim: SimNode, controller: ControllerNode, options: argparse.Namespace) -> None:
        self.sim = sim
        super().__init__(sim, controller, options, realtime=sim.config.mode == "realtime",
                         priority=sim.config.fifo_priority, extra=sim.run.extra)
        self._started = False
        sim.run.log_with(self._log_off_the_loop)
        self.loop = ControlLoop(
            sim.session, self.loop_controller, self.outbox, self.publish_sample, controller.publish_answer,
            realtime=self.realtime, rate_hz=sim.config.rate_hz, overrun=SIM_OVERRUN, pace=self.pace)
        if options.profile is not None:
            self.loop.record_profile(sim.config.n_samples or PROFILE_UNBOUNDED_SAMPLES)
        self.loop.on_realtime_start = lambda: self.log_lookahead("sample 0 answered: the 1 kHz loop starts")
        self._start_timer = sim.create_timer(0.005, self._try_start, clock=steady_clock())
        self.thread = threading.Thread(target=self._run, name="control_loop", daemon=True)
        sim.composed_loop = self  # the plant node knows what drives it (tests reach the loop so)

    # --- observers ---------------------------------------------------------------------------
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
        self.loop_thread_starts()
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
            self.finishing()
            if self.options.profile is not None and self.loop.profile is not None:
                np.savez(self.options.profile, points=np.array(PROFILE_POINTS),
                         ticks=self.loop.profiled_ticks())
            self.sim.finish(code)


class ComposedBridge(Composition):
    """The hardware bridge and the controller: the bridge's UDP thread is the loop.

    Paced by the rig (it wakes on each state datagram, select() with a period's timeout as
    the standalone bridge), each rig state k is answered on that thread: the controller's
    answer to sample k (:meth:`LoopController.answer`, never waiting for a reference;
    sample 0, the hand-shake, asked again at every rig state until answered, and answered
    only once the references reach the controller's ``start_lookahead``), the answer
    through the bridge's safety layer (clamp or reject, watchdog, position latch: the
    rules of a command from the topic) and the command datagram to the rig; then the
    sample and the answer go to the observers' outbox (/joint_states, /grf, /clock,
    /effort_controller/commands, /controller/state). A sample without an answer (its
    reference missing) sends nothing: the rig holds the newest command, the bridge counts
    a late command and the safety layer's watchdog holds the leg after ``watchdog_s``.
    """

    loop_name = "rig_loop"

    def __init__(self, bridge: HardwareBridge, controller: ControllerNode,
                 options: argparse.Namespace) -> None:
        self.bridge = bridge
        super().__init__(bridge, controller, options, realtime=True, priority=bridge.config.fifo_priority,
                         extra=bridge.run.extra)
        bridge.log_with(self._log_off_the_loop, self._log_off_the_loop_info)
        bridge.composed_loop = self
        self._lookahead_done = False
        if options.profile is not None:
            bridge.record_profile(bridge.config.n_samples or PROFILE_UNBOUNDED_SAMPLES)
            # The other threads' work, stamped: which of it a late-read state arrived during.
            work = bridge.profile.work
            bridge.command_beat = controller.command_beat = StampedBeat(self.beat, work["executor"])
            self.outbox.work_log = work["observers"]
        bridge.start_io(on_start=self.loop_thread_starts)

    def may_start(self) -> bool:
        """The start gate's controller half: its readers and a reference node matched."""
        return self.controller.is_ready()

    def answer(self, sample):
        """On the loop's thread: the controller's answer to sample k, or None."""
        t0 = time.perf_counter()
        if sample.k == 0 and not self._lookahead_done:
            n = self.bridge.config.n_samples
            if not self.loop_controller.lookahead_ready(None if n is None else n - 1):
                return None  # the rig held: sample 0 is asked again at its next state
            self._lookahead_done = True
            self.log_lookahead("sample 0 goes to the controller")
        answer = self.loop_controller.answer(sample, wait=False)
        if answer is not None:
            self.controller.counters.latency.add(time.perf_counter() - t0)
            self.controller.counters.commands.tick()
        return answer

    def finishing(self) -> None:
        first = not self._finished_observing
        super().finishing()
        if first and self.bridge.profile is not None:
            self.bridge.profile.save(self.options.profile)

    def observe(self, sample, answer) -> None:
        """On the loop's thread, after the command went out: the sample and the answer to
        the observers (either may be None)."""
        if sample is not None:
            self.pace(sample.k)
            self.outbox.put(self.publish_sample, sample)
        if answer is not None:
            self.outbox.put(self.controller.publish_answer, answer)


def main(args=None) -> int:
    argv = sys.argv if args is None else args
    options = parse_options(remove_ros_args(argv)[1:])
    stop = _StopSignals()
    die_with_parent()
    if options.publication is not None:
        os.environ["RMW_FASTRTPS_PUBLICATION_MODE"] = options.publication.upper()
    if options.rest_cpus is not None:  # before ROS starts its threads: they inherit it
        cpu_pin.pin_every_thread(options.rest_cpus)
    join_ros(argv)
    sys.setswitchinterval(options.switch_interval_us * 1e-6)
    plant = controller = composed = None
    code = 0
    try:
        try:
            controller = ControllerNode(composed=True, parameter_overrides=overrides(options.controller))
            if options.plant == "hardware":
                plant = HardwareBridge(composed=True, parameter_overrides=overrides(options.bridge))
                composed = ComposedBridge(plant, controller, options)
            else:
                plant = SimNode(composed=True, parameter_overrides=overrides(options.sim))
                composed = ComposedLoop(plant, controller, options)
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        executor = make_executor()
        executor.add_node(plant)
        executor.add_node(controller)
        freeze_startup_heap()
        while not plant.done.done() and not stop.received:
            executor.spin_until_future_complete(plant.done, timeout_sec=0.1)
        if not plant.done.done() and isinstance(composed, ComposedLoop):
            # A signal: the loop stops after its tick, the run is finalised. (The bridge's
            # run is finalised as it is destroyed, as the standalone bridge's.)
            composed.stopping = True
            if not composed.started:
                plant.finish(0)
            deadline = time.monotonic() + 5.0
            while not plant.done.done() and time.monotonic() < deadline:
                executor.spin_until_future_complete(plant.done, timeout_sec=0.1)
        code = plant.exit_code
    except (KeyboardInterrupt, ExternalShutdownException):
        code = plant.exit_code if plant is not None else 0
    finally:
        for node in (plant, controller):  # the plant first: its last word follows the controller's
            if node is not None:
                flush_publishers(node)
                node.destroy_node()
        rclpy.try_shutdown()
    return code
