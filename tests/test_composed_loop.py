"""The composed real-time loop in-process (private context, own domain): sim_node and
controller_node composed, the reference node and an observer beside them, realtime.

* every command is the control law's for its state (a fresh core controller, replayed on
  what the nodes published, gives the same efforts bit for bit);
* the loop does not wait on the executor's thread: with that thread blocked in a
  callback, the loop goes on ticking (the test waits on the loop's own ticks, not on time);
* a stalled reference node never delays a command: each sample still gets its tick, the
  samples without a reference are counted and the command is held, then zeroed;
* the clock the reference node follows never waits behind the observers: with the
  observers' thread stuck, /clock goes on from the loop.

ROS domain ids 60–64 are this file's.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest
from rclpy.parameter import Parameter

from control_loop.process import ComposedLoop, parse_options
from controller_node.node import ControllerNode
from controller_node.session import MISSING_REFERENCE
from prosthesis_core.controller import AdaptiveImpedanceController
from prosthesis_core.gait import load_gait
from reference_node.node import ReferenceNode
from sim_node.node import SimNode
from stack_common import contract as c
from tests.ros_helpers import Observer, executor_for, ros_context, spin_until, stall_reference_after

RATE = 1000.0


def run_composed(domain_id: int, duration_s: float, *, lookahead: int = 500, during=None):
    """Run the composed loop to its end; ``during(executor, nodes, loop)`` is called between
    spins. Returns (observer, sim, controller, loop)."""
    with ros_context(domain_id) as context:
        observer = Observer(context)
        reference = ReferenceNode(context=context, parameter_overrides=[
            Parameter("use_sim_time", value=True), Parameter("wait_for_subscribers", value=1),
            Parameter("lookahead", value=lookahead)])
        controller = ControllerNode(composed=True, context=context, parameter_overrides=[
            Parameter("use_sim_time", value=True), Parameter("wait_for_subscribers", value=1)])
        sim = SimNode(composed=True, context=context, parameter_overrides=[
            Parameter("mode", value="realtime"), Parameter("duration_s", value=duration_s),
            Parameter("wait_for_subscribers", value=1)])
        loop = ComposedLoop(sim, controller, parse_options([]))
        nodes = {"observer": observer, "reference": reference, "controller": controller, "sim": sim}
        with executor_for(context, *nodes.values()) as executor:
            finished = spin_until(executor, lambda: sim.done.done() or (during is not None and
                                                                        during(executor, nodes, loop)),
                                  timeout_s=120)
            finished = finished and spin_until(executor, sim.done.done, timeout_s=120)
            spin_until(executor, lambda: len(observer.states) >= sim.k, timeout_s=5)
            assert finished and sim.exit_code == 0, sim.summary()
            for _ in range(20):
                executor.spin_once(timeout_sec=0.01)
            return observer, sim, controller, loop


@pytest.fixture(scope="module")
def blocked_executor_run():
    """A 0.5 s run; at sample 100 the executor's thread blocks inside a callback until the
    loop has ticked 150 more times (a deadlock, and a failed test, if the loop waited on it)."""
    ticks_while_blocked = []
    release = threading.Event()
    state = {"blocked": False}

    def during(executor, nodes, loop):
        if not state["blocked"] and nodes["sim"].k >= 100:
            state["blocked"] = True
            start = nodes["sim"].k
            loop.loop.on_tick = lambda k: release.set() if k >= start + 150 else None
            released = release.wait(timeout=60)  # the executor's thread, stuck here
            ticks_while_blocked.append((released, nodes["sim"].k - start))
        return False

    observer, sim, controller, loop = run_composed(60, 0.5, during=during)
    return observer, sim, controller, ticks_while_blocked, loop


def test_every_command_is_the_control_law_for_its_state(blocked_executor_run):
    observer, sim, controller, _, _ = blocked_executor_run
    gait = load_gait()
    core = AdaptiveImpedanceController(controller.session.controller.config)
    answered = sorted(observer.cstates)
    assert len(answered) >= 0.9 * sim.k and sim.k == 500
    u_slice = c.CONTROLLER_STATE_SLICES["u"]
    for k in answered:  # the loop steps the controller on exactly these samples, in order
        s = observer.states[k]
        ref = gait.sample(k / RATE)
        u = core.step(s.q, s.dq, observer.grf[k], ref[0:3], ref[3:6], ref[6:9])
        np.testing.assert_array_equal(observer.cstates[k][u_slice], u, err_msg=f"sample {k}")
        if k + 1 in observer.states:  # applied at once, over the period that ends at k + 1
            np.testing.assert_array_equal(observer.states[k + 1].effort, u)
    assert len(observer.commands) == len(answered) + controller.counters.watchdog_events


def test_the_loop_ticks_on_while_the_executor_thread_is_blocked(blocked_executor_run):
    _, _, _, ticks_while_blocked, _ = blocked_executor_run
    assert ticks_while_blocked and ticks_while_blocked[0][0], ticks_while_blocked
    assert ticks_while_blocked[0][1] >= 150


def test_the_executors_timed_work_starts_on_the_loops_beat(blocked_executor_run):
    """The reference intake (every 5 ms) and both nodes' diagnostics (every 0.5 s) wait for
    the loop's next command before they take the GIL (stack_common.handover.CommandBeat);
    the references still reach every sample but those of the blocked stretch."""
    observer, sim, controller, _, loop = blocked_executor_run
    assert sim.command_beat is loop.beat and controller.command_beat is loop.beat
    assert loop.beat.beats == sim.k == 500  # a beat a sample, after its command
    waited_for_a_command = loop.beat.waited - loop.beat.timed_out
    assert waited_for_a_command >= 10, (loop.beat.waited, loop.beat.timed_out)
    assert len(observer.cstates) >= 0.9 * sim.k


def test_both_nodes_report_on_diagnostics(blocked_executor_run):
    observer, sim, _, _, _ = blocked_executor_run
    plant = observer.diagnostics[c.SIM_NODE]
    assert plant["final"] == "true" and int(plant["steps"]) == 500
    assert plant["topology"] == "composed" and plant["observer_drops"] == "0"
    assert int(plant["beat_waits"]) > 0 and "beat_timeouts" in plant  # realtime: on the beat
    assert "tick_lateness_p99_us" in plant and "state_to_command_latency_p99_us" in plant
    assert int(observer.diagnostics[c.CONTROLLER_NODE]["samples_answered"]) >= 450


def test_a_stalled_reference_node_never_delays_a_command():
    """The reference node stalls after sample 150's reference (its publisher goes silent):
    every sample still gets its tick and its command (held, then the watchdog's zero), the
    samples without a reference are counted. The stall is at a sample, not at a moment, so
    it falls the same however late the node's own look-ahead runs on a loaded machine (with
    the default look-ahead the first 150 are out long before the loop needs them); 500
    samples: the leg leaves the contract's bounds only after ~495 samples of zero effort."""
    last_sent = 150

    def during(executor, nodes, loop):
        stall_reference_after(nodes["reference"], last_sent)  # the first call: before it publishes
        return False

    n = 500
    observer, sim, controller, loop = run_composed(61, n / RATE, during=during)
    assert sim.k == n and sorted(observer.states) == list(range(n))  # every tick, every sample
    last_ref = controller.references.newest
    assert last_ref == last_sent
    missing = controller.counters.rejects.counts[MISSING_REFERENCE]
    assert missing >= n - last_ref - 2
    assert sim.run.late_commands + controller.counters.watchdog_events >= n - last_ref - 1
    # Held at first, then the watchdog's zero effort (state_timeout_s 50 ms of wall time,
    # about 50 samples: the loop never runs ahead of the wall clock; 100 leaves room for a
    # late tick).
    zeroed = [k for k in range(last_ref + 100, n) if np.all(observer.states[k].effort == 0.0)]
    assert len(zeroed) == n - (last_ref + 100)
    assert int(observer.diagnostics[c.CONTROLLER_NODE][f"rejected.{MISSING_REFERENCE}"]) == missing


def test_a_reference_from_the_future_never_enters_the_loops_window():
    """Composed, the executor thread fills the loop's reference window: a /reference stamped
    beyond the window's bound is rejected there (``reference_future_stamp``), before it can
    take the slot of a near sample's reference (the window is a ring: k + 4096·n shares the
    slot of k). The near sample keeps its own reference and is answered with it; the run's
    last /diagnostics is the controller's final report."""
    from trajectory_msgs.msg import JointTrajectory

    from stack_common.conversions import reference_msg
    from stack_common.handover import WINDOW_SIZE

    forged = {}

    def during(executor, nodes, loop):
        observer, sim = nodes["observer"], nodes["sim"]
        if "pub" not in forged:
            forged["pub"] = observer.create_publisher(JointTrajectory, c.REFERENCE, c.REFERENCE_QOS)
        elif "near" not in forged and sim.k >= 100 and forged["pub"].get_subscription_count() >= 1:
            near = sim.k + 200  # its reference is in the window already (look-ahead 500)
            forged["near"] = near
            for k in (near + 10 * WINDOW_SIZE, near + 100_000 * WINDOW_SIZE):
                forged["pub"].publish(reference_msg(k, RATE, np.full(9, 0.25)))
        return False

    # 1 s: the executor takes the two forged references long before the final report (with
    # 0.6 s the report once lacked them, on a loaded machine).
    observer, sim, controller, _ = run_composed(62, 1.0, during=during)
    near = forged["near"]
    assert controller.counters.reference_rejects.counts["reference_future_stamp"] == 2
    np.testing.assert_array_equal(controller.references.get(near), load_gait().sample(near / RATE))
    assert near in observer.cstates  # answered, with its own reference
    final = observer.diagnostics[c.CONTROLLER_NODE]
    assert final["final"] == "true" and final["rejected.reference_future_stamp"] == "2"


def test_the_clock_goes_on_while_the_observers_thread_is_stuck():
    """The observers' thread sticks at sample 100's /joint_states (their backlog grows, as on
    a loaded machine) until a /clock reader has heard sample 150: the loop publishes the
    clock itself, so the reference node, which follows it, keeps its look-ahead. A deadlock
    (released by the timeout, a failed test) if the clock waited behind the observers. Then
    the observers catch up, and every sample's clock arrives, once. (Not every state need
    reach this reader: the backlog goes out in one burst.)"""
    from rosgraph_msgs.msg import Clock

    from stack_common.conversions import sample_from_ns

    stuck_at, heard = 100, 150
    release = threading.Event()
    seen = {"clock": [], "installed_at": None, "released": None}

    def during(executor, nodes, loop):
        observer, sim = nodes["observer"], nodes["sim"]
        if seen["installed_at"] is None:
            seen["installed_at"] = sim.k
            observer.create_subscription(Clock, c.CLOCK, lambda m: seen["clock"].append(
                sample_from_ns(m.clock.sec * 10**9 + m.clock.nanosec, RATE)), c.CLOCK_QOS)
            publish = sim.sample_messages

            def stuck(sample, with_clock=True):  # on the observers' thread
                if sample.k == stuck_at:
                    release.wait(timeout=10)
                return publish(sample, with_clock)

            sim.sample_messages = stuck
        elif seen["released"] is None and max(seen["clock"], default=-1) >= heard:
            seen["released"] = (max(observer.states, default=-1), loop.outbox.backlog)
            release.set()
        return False

    n = 500
    observer, sim, _, loop = run_composed(63, n / RATE, during=during)
    assert seen["installed_at"] < stuck_at
    assert seen["released"] is not None, "the clock stopped with the observers' thread"
    newest_state, backlog = seen["released"]
    assert newest_state < stuck_at and backlog >= heard - stuck_at  # the observers were stuck
    assert loop.outbox.backlog == 0 and max(observer.states) == n - 1
    assert sorted(seen["clock"]) == list(range(n))
