"""The plant contract of ros2_ws/INTERFACES.md as an abstract test class.

Every plant implementation (sim_node, the hardware bridge in front of a rig) subclasses
:class:`PlantContract` and supplies ``start_plant``; the checks are the same for all:
topics, types, QoS, joint names, units and signs, stamps, the rate in stamps, the effort
echoed, the GRF frame, and the closed-loop response to commands. (pyswarms'
``abc_test_optimizer.py`` pattern.)

The test plays the controller: :class:`ContractController` answers every state with the
core's AdaptiveImpedanceController on the bundled gait, so the leg walks as in a trial.
A plant composed with its controller (``control_loop``: ``answers_itself``) is only
observed: the test records the commands from /controller/state, and the same checks hold.
It uses gains that tolerate a late command (Kd = λ = 30): with the paper's gains the 1 kHz
loop diverges within ~35 samples once commands arrive one period late (offline check in
docs/hardware.md), which a realtime plant on a loaded machine cannot rule out.
"""

from __future__ import annotations

import abc
import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import WrenchStamped
from rclpy.context import Context
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from prosthesis_core.controller import (
    PAPER_GAINS,
    AdaptiveImpedanceController,
    ControllerConfig,
    ControllerGains,
)
from prosthesis_core.gait import csu_gait
from prosthesis_core.params import LegParams, TreadmillParams
from prosthesis_core.plant import PlantConfig, PlantSimulator
from stack_common import contract as c
from stack_common.conversions import command_msg, grf_from_msg, joint_state_from_msg, time_to_ns

RATE_HZ = 1000.0
DELAY_TOLERANT_GAINS = ControllerGains(Kd=(30.0, 30.0, 30.0), lam=(30.0, 30.0, 30.0), mu=PAPER_GAINS.mu)
REPO = Path(__file__).resolve().parent.parent


@dataclass
class Recording:
    """What the test saw, by sample index k."""

    states: dict = field(default_factory=dict)  # k -> JointSample
    raw_states: list = field(default_factory=list)  # JointState messages in arrival order
    grf: dict = field(default_factory=dict)  # k -> WrenchStamped
    clock_ns: list = field(default_factory=list)
    commands: dict = field(default_factory=dict)  # k answered -> effort sent
    diagnostics: list = field(default_factory=list)


class ContractController(Node):
    """Answers each (state, GRF) pair of one sample with the core controller's effort, or
    (``answer=False``, a plant with its own controller) records the answers it sees."""

    def __init__(self, context: Context, recording: Recording, answer: bool = True) -> None:
        super().__init__("contract_controller", context=context)
        self.rec = recording
        self.answers = answer
        self.gait = csu_gait()
        self.core = AdaptiveImpedanceController(ControllerConfig(gains=DELAY_TOLERANT_GAINS, rate_hz=RATE_HZ))
        self.pub = self.create_publisher(Float64MultiArray, c.COMMANDS, c.COMMAND_QOS)
        self.create_subscription(JointState, c.JOINT_STATES, self._on_state, c.STATE_QOS)
        self.create_subscription(WrenchStamped, c.GRF, self._on_grf, c.STATE_QOS)
        self.create_subscription(Clock, c.CLOCK, lambda m: self.rec.clock_ns.append(time_to_ns(m.clock)),
                                 c.CLOCK_QOS)
        self.create_subscription(DiagnosticArray, c.DIAGNOSTICS, self.rec.diagnostics.append,
                                 c.DIAGNOSTICS_QOS)
        if not answer:
            self.create_subscription(Float64MultiArray, c.CONTROLLER_STATE, self._on_controller_state,
                                     c.CONTROLLER_STATE_QOS)
            self.create_subscription(Float64MultiArray, c.COMMANDS, lambda m: None, c.COMMAND_QOS)
        self._pending = None

    def _on_controller_state(self, msg: Float64MultiArray) -> None:
        k = int(round(msg.data[0] * RATE_HZ))
        self.rec.commands[k] = np.array(msg.data[c.CONTROLLER_STATE_SLICES["u"]])

    def _on_grf(self, msg: WrenchStamped) -> None:
        g = grf_from_msg(msg, RATE_HZ)
        self.rec.grf[g.k] = msg
        self._answer()

    def _on_state(self, msg: JointState) -> None:
        s = joint_state_from_msg(msg, RATE_HZ)
        self.rec.raw_states.append(msg)
        self.rec.states[s.k] = s
        self._pending = s
        self._answer()

    def _answer(self) -> None:
        s = self._pending
        if not self.answers or s is None or s.k not in self.rec.grf:
            return
        self._pending = None
        g = grf_from_msg(self.rec.grf[s.k], RATE_HZ)
        ref = self.gait.sample(s.k / RATE_HZ)
        u = self.core.step(s.q, s.dq, (g.fx, g.fz), ref[0:3], ref[3:6], ref[6:9])
        self.rec.commands[s.k] = u
        self.pub.publish(command_msg(u))


class PlantHandle(abc.ABC):
    """A running plant: its ROS nodes (spun by the test) and how to stop it."""

    node_name: str
    nodes: list
    realtime: bool
    effort_limit: np.ndarray | None = None  # a plant that clamps efforts says where
    answers_itself = False  # composed with its controller: the test only observes

    @abc.abstractmethod
    def finished(self) -> bool: ...

    @abc.abstractmethod
    def stop(self) -> None: ...

    def report(self) -> str:
        """What the plant said about its run (for assertion messages)."""
        return ""


class ProcessPlant(PlantHandle):
    """A plant that runs as its own process (``python -m ...``), as launch.sh starts it."""

    def __init__(self, argv: list[str], node_name: str, domain_id: int, *, realtime: bool = True,
                 nodes=(), answers_itself: bool = False, on_stop=None) -> None:
        """``nodes``: the test's own nodes the process needs (spun by the test, e.g. the
        reference node of a process that answers itself); ``on_stop`` ends them."""
        env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id), PYTHONUNBUFFERED="1")
        self.log = tempfile.TemporaryFile(mode="w+")  # noqa: SIM115 (closed in stop())
        self.proc = subprocess.Popen([sys.executable, "-m", *argv], cwd=REPO, env=env,
                                     stdout=self.log, stderr=subprocess.STDOUT, text=True)
        self.node_name, self.realtime, self.nodes, self._on_stop = node_name, realtime, list(nodes), on_stop
        self.answers_itself = answers_itself

    def finished(self) -> bool:
        return self.proc.poll() is not None

    def output(self) -> str:
        if self.log.closed:
            return ""
        self.log.seek(0)
        return self.log.read()

    def report(self) -> str:
        return self.output()[-3000:]

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self.log.close()
        if self._on_stop:
            self._on_stop()


class PlantContract(abc.ABC):
    """Subclass, set ``domain_id`` and implement ``start_plant(context, duration_s)``."""

    domain_id: int
    duration_s = 0.6

    @abc.abstractmethod
    def start_plant(self, context: Context, duration_s: float) -> PlantHandle: ...

    @pytest.fixture(scope="class")
    @classmethod
    def run(cls):
        context = Context()
        rclpy.init(context=context, domain_id=cls.domain_id)
        rec = Recording()
        plant = cls().start_plant(context, cls.duration_s)
        ctl = ContractController(context, rec, answer=not plant.answers_itself)
        executor = EventsExecutor(context=context)
        for node in (ctl, *plant.nodes):
            executor.add_node(node)
        graph = {}
        deadline = time.monotonic() + 30.0 + cls.duration_s * 3
        try:
            while not plant.finished() and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.05)
                if not graph and len(rec.states) > 10:
                    with contextlib.suppress(RuntimeError):  # NodeNameNonExistentError: not discovered yet
                        graph = _graph(ctl, plant.node_name)
            # The last messages in flight: spin until 0.3 s pass without one (a fast plant can
            # finish with thousands still queued for this node), at most 20 s.
            end, seen = time.monotonic() + 20.0, None
            quiet_since = time.monotonic()
            while time.monotonic() < end and time.monotonic() - quiet_since < 0.3:
                executor.spin_once(timeout_sec=0.02)
                now_seen = (len(rec.raw_states), len(rec.grf), len(rec.commands), len(rec.clock_ns))
                if now_seen != seen:
                    seen, quiet_since = now_seen, time.monotonic()
            assert plant.finished(), "the plant did not finish its run in time: " + plant.report()
            if isinstance(plant, ProcessPlant):
                assert plant.proc.returncode == 0, plant.output()
            yield plant, rec, graph
        finally:
            plant.stop()
            executor.shutdown()
            ctl.destroy_node()
            rclpy.shutdown(context=context)

    # --- the contract -------------------------------------------------------------------------
    def test_topics_types_and_qos(self, run):
        plant, rec, graph = run
        pubs, subs, qos = graph["pubs"], graph["subs"], graph["qos"]
        assert pubs[c.resolve(c.JOINT_STATES)] == ["sensor_msgs/msg/JointState"]
        assert pubs[c.resolve(c.GRF)] == ["geometry_msgs/msg/WrenchStamped"]
        assert pubs[c.resolve(c.DIAGNOSTICS)] == ["diagnostic_msgs/msg/DiagnosticArray"]
        assert pubs[c.resolve(c.CLOCK)] == ["rosgraph_msgs/msg/Clock"]
        if plant.answers_itself:  # its controller is in the same thread: no command topic read
            assert c.resolve(c.COMMANDS) not in subs
        else:
            assert subs[c.resolve(c.COMMANDS)] == ["std_msgs/msg/Float64MultiArray"]
        for topic in (c.JOINT_STATES, c.GRF):
            reliability, durability = qos[topic]
            assert reliability == ReliabilityPolicy.RELIABLE and durability == DurabilityPolicy.VOLATILE

    def test_joint_names_lengths_and_frames(self, run):
        _, rec, _ = run
        assert len(rec.raw_states) > 100
        for msg in rec.raw_states:
            assert list(msg.name) == list(c.JOINT_NAMES)
            assert len(msg.position) == len(msg.velocity) == len(msg.effort) == 3
            assert msg.header.frame_id == ""
            assert np.all(np.isfinite(msg.position)) and np.all(np.isfinite(msg.velocity))

    def test_stamps_are_samples_strictly_increasing(self, run):
        plant, rec, _ = run
        stamps = [time_to_ns(m.header.stamp) for m in rec.raw_states]
        # Sample 0 may be re-sent until it is answered (the trial clock starts with that answer).
        while len(stamps) > 1 and stamps[0] == stamps[1] == 0:
            stamps.pop(0)
        assert all(b > a for a, b in zip(stamps, stamps[1:], strict=False))
        for ns in stamps:  # exactly t_k = k / rate
            assert ns == int(round(round(ns * RATE_HZ / 1e9) * 1e9 / RATE_HZ))
        ks = np.array(sorted(rec.states))
        steps = np.diff(ks)
        if plant.realtime:  # a lost packet or a missed period is a gap, never a shift
            n = int(round(self.duration_s * RATE_HZ))
            assert np.all(steps >= 1) and ks[-1] - ks[0] < 2 * n and len(ks) > 0.3 * n
        else:
            assert np.all(steps == 1) and ks[0] == 0
            assert len(ks) == int(round(self.duration_s * RATE_HZ))

    def test_clock_follows_the_samples(self, run):
        _, rec, _ = run
        clock = np.array(rec.clock_ns)
        assert clock.size > 100 and np.all(np.diff(clock) > 0)
        stamps = {time_to_ns(m.header.stamp) for m in rec.raw_states}
        assert np.mean([ns in stamps for ns in clock]) > 0.99

    def test_grf_frame_signs_and_stamps(self, run):
        _, rec, _ = run
        beta = TreadmillParams().beta
        contact = 0
        for msg in rec.grf.values():
            assert msg.header.frame_id == c.GRF_FRAME
            w = msg.wrench
            assert w.force.y == 0.0 and w.torque.x == w.torque.y == w.torque.z == 0.0
            assert w.force.x <= 0.0 <= w.force.z  # the belt drags the foot back and pushes it up
            assert w.force.x == pytest.approx(-beta * w.force.z, abs=1e-9)  # Eq. 4
            contact += w.force.z > 0
        assert contact > 10  # the foot met the belt during the run
        both = set(rec.grf) & set(rec.states)
        assert len(both) >= 0.95 * len(rec.states)  # one GRF per state, with the same stamp

    def test_effort_is_the_command_applied(self, run):
        plant, rec, _ = run
        ks = sorted(rec.states)
        limit = plant.effort_limit
        sent = [u if limit is None else np.clip(u, -limit, limit) for u in rec.commands.values()]
        matches = 0
        for k in ks[1:]:
            applied = rec.states[k].effort
            answer = rec.commands.get(k - 1)
            if answer is not None and np.array_equal(applied, answer if limit is None
                                                      else np.clip(answer, -limit, limit)):
                matches += 1
            else:
                # Realtime: an older command (a late answer) or a safe zero; never anything else.
                assert plant.realtime
                assert np.all(applied == 0.0) or any(np.array_equal(applied, u) for u in sent), \
                    f"sample {k}: applied {applied}, the answer to {k - 1} was {answer}"
        if plant.realtime:
            clip = (lambda u: u) if limit is None else (lambda u: np.clip(u, -limit, limit))
            lags = {j: sum(1 for k in ks if k - j in rec.commands and np.array_equal(
                rec.states[k].effort, clip(rec.commands[k - j]))) for j in range(-2, 4)}
            assert matches > 0, f"{lags} {ks[:5]} {sorted(rec.commands)[:5]}" + plant.report()
        else:
            assert matches == len(ks) - 1

    def test_the_state_answers_the_applied_effort(self, run):
        """Sample k+1 is sample k integrated over one period with the effort reported at k+1
        (Eq. 1, the core's RK4): a check of the response to commands that needs no timing."""
        plant, rec, _ = run
        model = PlantSimulator(LegParams(), TreadmillParams(), PlantConfig(RATE_HZ, 4), np.zeros(6))
        exact = held = 0
        pairs = [k for k in sorted(rec.states) if k + 1 in rec.states]
        for k in pairs:
            now, nxt = rec.states[k], rec.states[k + 1]
            model.reset(now.state)
            model.step(nxt.effort)
            if np.array_equal(model.state, nxt.state):
                exact += 1
            else:  # a rig on its stand or caught on its end stops: at rest, no effort
                on_stand = np.array_equal(nxt.state, now.state) or np.all(nxt.dq == 0.0)
                assert plant.realtime and on_stand and np.all(nxt.effort == 0), \
                    f"sample {k + 1} is not sample {k} integrated with effort {nxt.effort}"
                held += 1
        # Realtime: the leg may be caught on the rig's end stops after a safety stop.
        assert exact >= (50 if plant.realtime else len(pairs)) and len(pairs) > 100
        if not plant.realtime:
            assert held == 0

    def test_the_leg_follows_the_commands(self, run):
        """Closed loop through the plant: the core controller keeps the leg on the gait.

        Lockstep only: in realtime, late commands on a loaded machine decide the outcome
        (the benchmark measures it; the bridge's safety layer catches a runaway leg).
        """
        plant, rec, _ = run
        if plant.realtime:
            pytest.skip("tracking in realtime depends on the machine's load: see benchmarks/bench_bridge.py")
        gait = csu_gait()
        err = np.array([rec.states[k].q - gait.sample(k / RATE_HZ)[:3] for k in sorted(rec.states)])
        assert np.sqrt(np.mean(err[:, 0] ** 2)) < 0.005, plant.report()  # m
        assert np.sqrt(np.mean(err[:, 1:] ** 2)) < 0.05  # rad

    def test_diagnostics_name_the_plant(self, run):
        plant, rec, _ = run
        names = {s.name for m in rec.diagnostics for s in m.status}
        assert plant.node_name in names


def _graph(node: Node, plant_name: str) -> dict:
    pubs = dict(node.get_publisher_names_and_types_by_node(plant_name, "/"))
    subs = dict(node.get_subscriber_names_and_types_by_node(plant_name, "/"))
    qos = {}
    for topic in (c.JOINT_STATES, c.GRF):
        for info in node.get_publishers_info_by_topic(topic):
            if info.node_name == plant_name:
                qos[topic] = (info.qos_profile.reliability, info.qos_profile.durability)
    return {"pubs": pubs, "subs": subs, "qos": qos}
