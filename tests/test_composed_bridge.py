"""The hardware bridge composed with the controller (``control_loop --plant hardware``),
in-process (private context, own domain) against the real rig emulator
(``python -m rig_emulator``, its own key) over loopback UDP:

* every effort the rig applied is the bridge's safety clamp of one controller answer, in
  the order they were answered, and each answer is the control law's for its state (a
  fresh core controller, replayed on what the nodes published, gives it bit for bit);
* a stalled reference node never delays a command: every rig state is still answered at
  once (the samples without a reference are counted, one each), the rig holds the newest
  command, the safety layer's watchdog trips and the rig is held at zero effort;
* ``--loop-cpu N``: the loop's thread runs on CPU N alone, the observers' on the others.

ROS domain ids 180–184 are this file's.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rclpy.parameter import Parameter

from control_loop.process import ComposedBridge, parse_options
from controller_node.node import ControllerNode
from controller_node.session import MISSING_REFERENCE
from hardware_bridge.link import REHANDSHAKE_S, write_new_key
from hardware_bridge.node import HardwareBridge
from hardware_bridge.profile import ANSWERED, ARRIVED, POINTS, UNSET, WOKE
from prosthesis_core.controller import AdaptiveImpedanceController
from prosthesis_core.gait import load_gait
from reference_node.node import ReferenceNode
from rig_emulator.process import EmulatorProcess
from stack_common import contract as c
from stack_common import cpu_pin
from tests.ros_helpers import RATE, Observer, executor_for, ros_context, spin_until, stall_reference_after

pytestmark = pytest.mark.processes  # starts the rig emulator (make test-fast skips it)

# Below the paper's peaks (3752 N, 201 N·m, 145 N·m): the clamp acts during the trial.
LIMITS = np.array([3000.0, 150.0, 120.0])


def run_composed_bridge(tmp_path, domain_id: int, duration_s: float, *, lookahead: int = 500, during=None,
                        bridge_params=(), loop_args=()):
    """The emulator, then the composed bridge, the reference node and an observer, to the end of
    the bridge's run; ``during(executor, nodes)`` between spins. Returns (observer, bridge,
    controller, the emulator's record)."""
    key = tmp_path / "rig.key"
    write_new_key(key)
    record = tmp_path / "rig.npz"
    rig = EmulatorProcess("--record", str(record), key_file=key).start()
    try:
        with ros_context(domain_id) as context:
            observer = Observer(context)
            reference = ReferenceNode(context=context, parameter_overrides=[
                Parameter("use_sim_time", value=True), Parameter("wait_for_subscribers", value=1),
                Parameter("lookahead", value=lookahead), Parameter("duration_s", value=duration_s)])
            controller = ControllerNode(composed=True, context=context, parameter_overrides=[
                Parameter("use_sim_time", value=True), Parameter("wait_for_subscribers", value=1)])
            bridge = HardwareBridge(composed=True, context=context, parameter_overrides=[
                Parameter("rig_port", value=rig.port), Parameter("rig_key_file", value=str(key)),
                Parameter("duration_s", value=duration_s), Parameter("wait_for_subscribers", value=1),
                Parameter("safety.effort_limit", value=LIMITS.tolist()), *bridge_params])
            ComposedBridge(bridge, controller, parse_options(["--plant", "hardware", *loop_args]))
            nodes = {"observer": observer, "reference": reference, "controller": controller, "bridge": bridge}
            with executor_for(context, *nodes.values()) as executor:
                finished = spin_until(executor, lambda: bridge.done.done() or (
                    during is not None and during(executor, nodes)), timeout_s=120)
                finished = finished and spin_until(executor, bridge.done.done, timeout_s=120)
                assert finished and bridge.exit_code == 0, bridge.summary()
                spin_until(executor, lambda: max(observer.states, default=-1) >= bridge.k, timeout_s=10)
                spin_until(executor, lambda: observer.diagnostics.get(c.BRIDGE_NODE, {}).get("final")
                           == "true", timeout_s=10)
                summary = bridge.summary()
    finally:
        rig.stop()
    return observer, summary, controller, dict(np.load(record))


@pytest.fixture(scope="module")
def walked(tmp_path_factory):
    return run_composed_bridge(tmp_path_factory.mktemp("walk"), 180, 0.6)


def test_every_effort_the_rig_applied_is_a_clamped_answer_of_the_control_law(walked):
    observer, summary, controller, record = walked
    assert summary["topology"] == "composed" and summary["end_reason"] is None
    # (600 samples; a rig that caught up missed periods at the end may cross it by a few)
    assert summary["steps"] >= 600
    # One session, unless the rig itself stalled longer than the bridge waits for a state
    # before it opens a new one (the machine's stall, seen on the rig's own clock).
    rig_silences = int(np.count_nonzero(np.diff(record["rig_time_ns"]) > REHANDSHAKE_S * 1e9))
    assert summary["rig_sessions"] == 1 or summary["rig_sessions"] - 1 <= rig_silences, summary
    gait = load_gait()
    session = controller.session
    core = AdaptiveImpedanceController(session.controller.config)
    limit = np.array(session.params.node["effort_limit"])
    u_slice = c.CONTROLLER_STATE_SLICES["u"]
    answered = sorted(observer.cstates)
    # (How many the loop answered, and how long the leg stays inside the limits, is the
    # machine's timing: the test shares its process and the GIL with the loop.)
    assert answered and answered[0] == 0 and len(answered) >= 50
    for k in answered:  # the loop steps the controller on exactly these samples, in order
        if np.all(observer.cstates[k][u_slice] == 0.0):
            break  # the controller's own zero effort (its watchdog, not the law): replayed no further
        s = observer.states[k]
        ref = gait.sample(k / RATE)
        u = np.clip(core.step(s.q, s.dq, observer.grf[k], ref[0:3], ref[3:6], ref[6:9]), -limit, limit)
        np.testing.assert_array_equal(observer.cstates[k][u_slice], u, err_msg=f"sample {k}")
    sent = [np.clip(observer.cstates[k][u_slice], -LIMITS, LIMITS) for k in answered]
    assert any(np.any(np.abs(observer.cstates[k][u_slice]) > LIMITS) for k in answered), \
        "the clamp never acted"
    # The rig's own record: each tick applied the newest command it had; every non-zero
    # effort is one of the clamped answers, and the answers come in the order given.
    applied = [e for e in record["effort"] if np.any(e != 0.0)]
    assert len(applied) >= 20
    assert any(np.any(np.abs(e) == LIMITS) for e in applied), "no clamped effort reached the rig"
    i = 0
    for effort in applied:
        while i < len(sent) and not np.array_equal(sent[i], effort):
            i += 1
        assert i < len(sent), f"the rig applied {effort}, which no answer (clamped) was, in order"
    assert int(observer.diagnostics[c.BRIDGE_NODE]["effort_clamped.hip_vertical"]) + \
        int(observer.diagnostics[c.BRIDGE_NODE]["effort_clamped.thigh"]) + \
        int(observer.diagnostics[c.BRIDGE_NODE]["effort_clamped.knee"]) >= 1


def test_the_composed_bridge_reports_on_the_plant_contract(walked):
    observer, summary, _, _ = walked
    bridge = observer.diagnostics[c.BRIDGE_NODE]
    assert bridge["final"] == "true" and int(bridge["steps"]) == summary["steps"] >= 600
    assert bridge["topology"] == "composed" and "observer_drops" in bridge
    assert "rig_round_trip_p99_us" in bridge and "state_to_command_latency_p99_us" in bridge
    assert observer.diagnostics[c.CONTROLLER_NODE]["final"] == "true"
    assert observer.commands  # /effort_controller/commands published for the recorder
    # Every sample the rig sent was published; a missed rig period is a gap in k, and so is a
    # state the link rejected (one of the old session's in flight when a new one opened).
    gaps = (summary["missed_periods"] + summary["states_lost"] + summary["observer_drops"]
            + sum(summary["rejected_packets"].values()))
    assert max(observer.states) == summary["steps"] - 1 and len(observer.states) >= summary["steps"] - gaps


def test_the_profile_stamps_each_answered_sample_stage_by_stage(tmp_path):
    """``--profile``: every answered sample's stamps, from the kernel's receive stamp to the
    hand-over, in the order of the critical path, and the rig's round trip for its command,
    which holds the bridge's in → out; ``python -m hardware_bridge.profile`` tabulates them."""
    path = tmp_path / "profile.npz"
    _, summary, _, _ = run_composed_bridge(tmp_path, 183, 0.4, loop_args=["--profile", str(path)])
    with np.load(path) as data:
        assert tuple(data["points"]) == POINTS
        rows, round_trip = data["rows"], data["round_trip_ns"]
        executor, observers = data["work_executor"], data["work_observers"]
    kept = np.all(rows != UNSET, axis=1)
    assert kept[0] and kept.sum() >= 50 and kept.sum() <= summary["steps"]
    stamped = rows[kept]
    stages = np.diff(stamped, axis=1)
    assert np.all(stages >= 0), "stages out of order: " + ", ".join(
        f"{POINTS[i]} → {POINTS[i + 1]} in {n} samples (worst {stages[:, i].min()} ns)"
        for i, n in enumerate((stages < 0).sum(axis=0)) if n)
    # The kernel's stamp is the datagram's arrival, within the run.
    assert np.all(np.abs(stamped[:, ARRIVED] - stamped[:, WOKE]) < 5e9)
    # The rig times the commands it applies from a leg under control (not a latched hold's,
    # which may come early in a run on a loaded machine).
    paired = kept & (round_trip != UNSET)
    paired[0] = False  # sample 0's answer waited for the references (its hand-shake)
    assert paired.sum() >= 5
    # No command reaches the rig before the controller answered. (Its ``sent`` stamp may come
    # after the rig has the command: the thread may be preempted right after sendto.)
    assert np.all(round_trip[paired] >= rows[paired, ANSWERED] - rows[paired, ARRIVED])
    # The other threads' work: the executor's intake (every 5 ms) and the observers' items
    # (two a sample), each piece from its start to its end.
    assert len(executor) >= 10 and len(observers) >= kept.sum()
    assert np.all(executor[:, 1] >= executor[:, 0]) and np.all(observers[:, 1] >= observers[:, 0])
    table = subprocess.run([sys.executable, "-m", "hardware_bridge.profile", str(path)],
                           capture_output=True, text=True, check=True).stdout
    assert "controller's answer" in table and "round trip" in table
    assert "after their arrival" in table and "an observer's item" in table


@pytest.mark.skipif(len(cpu_pin.allowed_cpus()) < 2, reason="one CPU: nothing to set the loop apart on")
def test_the_loop_thread_runs_alone_on_its_cpu_and_the_observers_on_the_others(tmp_path):
    allowed = cpu_pin.allowed_cpus()
    loop_cpu = max(allowed)
    seen: dict[str, set[int]] = {}

    def during(_executor, _nodes):  # the threads' CPUs while the loop runs
        for task in os.listdir("/proc/self/task"):
            try:
                name = Path(f"/proc/self/task/{task}/comm").read_text().strip()
                if name in ("rig_loop", "observers"):
                    seen[name] = os.sched_getaffinity(int(task))
            except OSError:  # the thread ended meanwhile (ProcessLookupError among them)
                pass
        return False

    _, summary, _, _ = run_composed_bridge(tmp_path, 184, 0.3, during=during,
                                           loop_args=["--loop-cpu", str(loop_cpu)])
    assert summary["loop_cpu"] == loop_cpu
    assert seen == {"rig_loop": {loop_cpu}, "observers": allowed - {loop_cpu}}


def test_a_stalled_reference_node_never_delays_a_command(tmp_path):
    """The reference node stalls after sample 150's reference (its publisher goes silent, at
    a sample however its look-ahead runs): every rig state is still answered at once, each
    sample without a reference counted once; the rig holds the newest command, then the
    safety layer's watchdog holds it at zero effort."""
    last_sent = 150

    def during(executor, nodes):
        stall_reference_after(nodes["reference"], last_sent)  # the first call: before it publishes
        return False

    n = 700
    # The position limits at the rig's end stops: a leg a loaded machine lets drift before
    # the stall must not latch (a latched bridge sends zero already: no watchdog to see).
    stops = [Parameter("safety.position_lower", value=[-0.49, 0.01, -0.49]),
             Parameter("safety.position_upper", value=[0.49, 3.09, 2.79])]
    observer, summary, controller, record = run_composed_bridge(tmp_path, 181, n / RATE, during=during,
                                                                bridge_params=stops)
    last_ref = controller.references.newest
    assert last_ref == last_sent, last_ref
    # Every sample from then on was offered to the controller on its own rig state, at once:
    # one missing_reference each (a loop that waited for the reference would have answered
    # a few with zero effort instead, one per reference_timeout_s).
    missing = controller.counters.rejects.counts[MISSING_REFERENCE]
    published_after = [k for k in observer.states if k > last_ref]
    assert missing >= len(published_after) - 2, (missing, len(published_after))
    # No command for watchdog_s: the watchdog's safe hold, as from the topic; unless the leg,
    # held on the last command, reached a position limit first (a loaded machine's late
    # answers let it drift): then the latch holds zero already, and the watchdog has nothing to do.
    assert summary["watchdog_trips"] >= 1 or summary["latched_fault"] is not None, summary
    # The rig at zero effort well before the end (the watchdog: 10 ms; the controller's own
    # zero after state_timeout_s): the last 100 samples all zero.
    tail = [k for k in sorted(observer.states) if k >= n - 100]
    assert tail and all(np.all(observer.states[k].effort == 0.0) for k in tail)
    assert np.all(record["effort"][-100:] == 0.0)
    final = observer.diagnostics[c.CONTROLLER_NODE]
    assert int(final[f"rejected.{MISSING_REFERENCE}"]) == missing
