"""Helpers of the rig tests (test_bridge_node, test_bridge_faults, test_rig_attacks).

:class:`FakeRig`, a scripted rig for the bridge's in-process tests: the rig's side of the
link (``RigSideLink``, the emulator's own) on a loopback socket, states at ~1 kHz, every
command it applies recorded, bad states injected on request. :class:`Stack`: recorder,
reference, controller, bridge and emulator as processes with their own rig key (or the
bridge and the controller composed in one process, ``topology="composed"``);
:class:`DiagnosticsWatch` reads the bridge's /diagnostics."""

from __future__ import annotations

import dataclasses
import os
import queue
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore
from std_msgs.msg import Float64MultiArray

from hardware_bridge import protocol as P
from hardware_bridge.link import KEY_FILE_ENV, RigKey, RigSideLink, resolve_key, write_new_key
from hardware_bridge.safety import SafetyConfig
from rig_emulator.process import REPO, EmulatorProcess
from stack_common.contract import COMMAND_QOS, COMMANDS

INSIDE = (0.0, 1.2, 0.3)


class FakeRig:
    """States sent to the session's peer every ~1 ms, each echoing the newest command's
    effort and seq. ``inject(seq_ahead=..., step_ahead=... or step=...)``: the next state goes
    out that far ahead of the newest sequence and step numbers (or at ``step``), with a valid
    tag (a rig that has the key); then the real stream goes on where it was."""

    def __init__(self, key: RigKey | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.link = RigSideLink(key or resolve_key(None, {}, "127.0.0.1"), watchdog_s=0.010)
        self.q = INSIDE
        self.commands: list[tuple[float, P.CommandPacket]] = []
        self.states_sent = 0
        self.last_sent: bytes | None = None
        self.step = 0
        self._spoofs: queue.Queue = queue.Queue()
        self.spoofed: list[tuple[int, int]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def inject(self, *, seq_ahead: int = 1, step_ahead: int = 1, step: int | None = None) -> None:
        self._spoofs.put((seq_ahead, step_ahead, step))

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            if select.select([self.sock], [], [], 0.0005)[0]:
                data, addr = self.sock.recvfrom(2048)
                cmd, reply = self.link.receive(data, addr, time.monotonic(), held=not self.commands)
                if reply is not None:
                    self.sock.sendto(reply, addr)
                if cmd is not None:
                    self.commands.append((time.monotonic(), cmd))
            if self.link.peer is not None and time.monotonic() >= next_t:
                next_t += 0.001
                self._send_state()

    def _send_state(self) -> None:
        last = self.commands[-1][1] if self.commands else None
        self.step += 1
        state = P.StatePacket(0, 0, self.step, time.monotonic_ns(), self.q, (0.0, 0.0, 0.0),
                              last.effort if last else (0.0, 0.0, 0.0), (0.0, 0.0),
                              cmd_seq=last.seq if last else 0)
        try:
            seq_ahead, step_ahead, step = self._spoofs.get_nowait()
        except queue.Empty:
            data, _ = self.link.seal_state(state)
        else:
            # A rig with the key, sending what it likes (the link's private numbers and key).
            seq = (self.link._state_seq + seq_ahead) % P.SEQ_MODULO
            step = self.step - 1 + step_ahead if step is None else step
            data = P.encode_state(dataclasses.replace(state, step=step), self.link._mac,
                                  session=self.link.session, seq=seq)
            self.spoofed.append((seq, step))
            self.step -= 1  # the real stream goes on where it was
        self.sock.sendto(data, self.link.peer)
        self.last_sent = data
        self.states_sent += 1

    def since(self, t: float) -> list[P.CommandPacket]:
        return [cmd for when, cmd in list(self.commands) if when >= t]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.sock.close()


# --- the stack as processes ------------------------------------------------------------------

LIMITS = np.array(SafetyConfig().effort_limit)
WATCHDOG_S = SafetyConfig().watchdog_s
PAPER_GAINS_FILE = REPO / "ros2_ws" / "config" / "paper_gains.yaml"
DELAY_TOLERANT_GAINS_FILE = REPO / "ros2_ws" / "config" / "delay_tolerant_gains.yaml"  # --plant hardware's
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def delay_tolerant_params(tmp_path: Path) -> Path:
    """paper_gains.yaml with Kd = λ = 30, which survive late commands (docs/hardware.md)."""
    doc = yaml.safe_load(PAPER_GAINS_FILE.read_text())
    params = doc["controller_node"]["ros__parameters"]
    params["Kd"] = [30.0, 30.0, 30.0]
    params["lambda"] = [30.0, 30.0, 30.0]
    out = tmp_path / "gains.yaml"
    out.write_text(yaml.safe_dump(doc))
    return out


TOPOLOGIES = ("distributed", "composed")


class Stack:
    """recorder, reference_node, controller_node, the bridge and the emulator as processes.

    ``topology="composed"``: the bridge and the controller in one process
    (``python -m control_loop --plant hardware``, named ``hardware_bridge`` as the bridge's
    process is); its controller is the composed one whatever ``controller`` says."""

    def __init__(self, tmp_path: Path, domain_id: int, duration_s: float, *, emulator_args=(),
                 bridge_params=(), controller=True, rig_port: int | None = None,
                 topology: str = "distributed") -> None:
        assert topology in TOPOLOGIES, topology
        self.topology = topology
        self.tmp, self.domain_id, self.duration_s = tmp_path, domain_id, duration_s
        self.bag = tmp_path / "bag"
        self.record = tmp_path / "rig.npz"
        self.stats = tmp_path / "rig.json"
        self.key = tmp_path / "rig.key"
        write_new_key(self.key)
        self.env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id), PYTHONUNBUFFERED="1",
                        **{KEY_FILE_ENV: str(self.key)})
        self.procs: dict[str, subprocess.Popen] = {}
        self._logs = {}
        self.emulator_args = ["--record", str(self.record), "--stats", str(self.stats), *emulator_args]
        self.rig = EmulatorProcess(*self.emulator_args, port=rig_port or 0, key_file=self.key)
        self.bridge_params = list(bridge_params)
        self.controller = controller
        self.params_file = delay_tolerant_params(tmp_path)

    def _start(self, name: str, *argv: str) -> None:
        log = open(self.tmp / f"{name}.log", "w")  # noqa: SIM115 (closed in stop)
        self._logs[name] = log
        self.procs[name] = subprocess.Popen([sys.executable, "-m", *argv], cwd=REPO, env=self.env,
                                            stdout=log, stderr=subprocess.STDOUT)

    def start(self) -> Stack:
        self._start("recorder", "recorder", "--ros-args", "-p", f"bag:={self.bag}")
        self._start("reference_node", "reference_node", "--ros-args", "-p", "rate_hz:=1000.0",
                    "-p", "use_sim_time:=true")
        if self.topology == "composed":
            return self._start_composed()
        if self.controller == "hold":  # a PD posture hold: survives any delay (hardware_bridge.hold)
            self._start("controller_node", "hardware_bridge.hold")
        elif self.controller:
            self._start("controller_node", "controller_node", "--ros-args",
                        "--params-file", str(self.params_file),
                        "-p", "use_sim_time:=true", "-p", "wait_for_subscribers:=2")
        self.rig.start()
        # Readers of /joint_states and /grf before sample 0: the recorder and controller_node
        # (the posture hold reads /joint_states only).
        readers = 1 if self.controller == "hold" else 2
        bridge = ["hardware_bridge", "--ros-args", "-p", f"rig_port:={self.rig.port}",
                  "-p", f"duration_s:={self.duration_s}", "-p", f"wait_for_subscribers:={readers}"]
        for p in self.bridge_params:
            bridge += ["-p", p]
        self._start("hardware_bridge", *bridge)
        return self

    def _start_composed(self) -> Stack:
        self.rig.start()
        # Readers of /joint_states and /grf before sample 0: the recorder only (the loop reads no topic).
        bridge = [f"rig_port={self.rig.port}", f"duration_s={self.duration_s}", "wait_for_subscribers=1",
                  *(p.replace(":=", "=", 1) for p in self.bridge_params)]
        argv = ["control_loop", "--plant", "hardware"]
        for p in bridge:
            argv += ["--bridge", p]
        argv += ["--controller", "use_sim_time=true", "--controller", "wait_for_subscribers=1",
                 "--ros-args", "--params-file", str(self.params_file)]
        self._start("hardware_bridge", *argv)
        return self

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text()

    def alive(self, name: str) -> bool:
        return self.procs[name].poll() is None

    def wait_bridge(self, timeout_s: float) -> int:
        try:
            return self.procs["hardware_bridge"].wait(timeout_s)
        except subprocess.TimeoutExpired:
            pytest.fail("the bridge did not finish its run:\n" + self.log("hardware_bridge")[-3000:])

    def stop(self) -> None:
        for name in ("hardware_bridge", "controller_node", "reference_node"):
            self._interrupt(name)
        self.rig.stop()
        self._interrupt("recorder", 20.0)
        for log in self._logs.values():
            log.close()

    def _interrupt(self, name: str, timeout_s: float = 10.0) -> None:
        proc = self.procs.get(name)
        if proc is not None:
            interrupt(proc, timeout_s)


def read_bag(bag: Path) -> dict:
    """Counts per topic, the bridge's last /diagnostics values and every safety event its
    reports named (each event is reported at once), with rosbags (not our reader)."""
    counts, bridge, events = {}, None, set()
    with Reader(bag) as reader:
        for con in reader.connections:
            counts[con.topic] = con.msgcount
        diag = [c for c in reader.connections if c.topic == "/diagnostics"]
        for con, _, raw in reader.messages(connections=diag):
            msg = TYPESTORE.deserialize_cdr(raw, con.msgtype)
            for status in msg.status:
                if status.name == "hardware_bridge":
                    bridge = {kv.key: kv.value for kv in status.values} | {"message": status.message}
                    if bridge.get("last_events", "none") != "none":
                        events.update(bridge["last_events"].split(" | "))
    return {"counts": counts, "bridge": bridge, "events": events}


class DiagnosticsWatch:
    """A private-context node that reads the bridge's /diagnostics (a few Hz)."""

    def __init__(self, domain_id: int) -> None:
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node("fault_test_watch", context=self.context)
        self.latest: dict | None = None
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 10)
        self.commands_seen = 0
        self.node.create_subscription(Float64MultiArray, COMMANDS, self._on_command, COMMAND_QOS)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def _on_diag(self, msg) -> None:
        for status in msg.status:
            if status.name == "hardware_bridge":
                self.latest = {kv.key: kv.value for kv in status.values} | {"message": status.message}

    def _on_command(self, _msg) -> None:
        self.commands_seen += 1

    def wait_for_commands(self, n: int, timeout_s: float) -> None:
        """Until ``n`` controller commands went by: sooner than the bridge's 2 Hz report."""
        end = time.monotonic() + timeout_s
        while self.commands_seen < n and time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.01)
        if self.commands_seen < n:
            pytest.fail(f"only {self.commands_seen} controller commands in {timeout_s:g} s")

    def wait_for(self, predicate, timeout_s: float, what: str) -> dict:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.05)
            if self.latest is not None and predicate(self.latest):
                return self.latest
        pytest.fail(f"the bridge never reported {what}; last: {self.latest}")

    def spin_until(self, future, timeout_s: float):
        end = time.monotonic() + timeout_s
        while not future.done() and time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.05)
        return future.result()

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


def released(d: dict) -> bool:
    """The controller's first command went to the rig: the leg is off its stand, so the rig
    is bound to this bridge whatever the leg does next (on a loaded machine a posture hold
    behind a slow link may drop it onto an end stop within a few dozen commands)."""
    return int(d.get("commands_sent", "0")) >= 1


def rig_record(stack: Stack) -> dict:
    return dict(np.load(stack.record))


def assert_nothing_unsafe(record: dict) -> None:
    effort = record["effort"]
    assert np.all(np.isfinite(effort))
    peak = np.abs(effort).max(axis=0)
    assert np.all(np.abs(effort) <= LIMITS), f"effort beyond the bridge's limits: {peak}"


def start_bridge(log: Path, domain_id: int, rig_port: int, key: Path, *params: str) -> subprocess.Popen:
    """``python -m hardware_bridge`` on its own, its output in ``log`` (closed with the process)."""
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id), PYTHONUNBUFFERED="1", **{KEY_FILE_ENV: str(key)})
    argv = [sys.executable, "-m", "hardware_bridge", "--ros-args", "-p", f"rig_port:={rig_port}"]
    for p in params:
        argv += ["-p", p]
    with open(log, "w") as out:
        return subprocess.Popen(argv, cwd=REPO, env=env, stdout=out, stderr=subprocess.STDOUT)


def bridge_summary(log: Path) -> dict:
    """The BRIDGE_SUMMARY line a bridge prints when it stops (JSON: a NaN in it fails)."""
    import json

    def no_constant(name: str):
        raise AssertionError(f"BRIDGE_SUMMARY holds {name}, which is not JSON")

    lines = [x for x in log.read_text().splitlines() if x.startswith("BRIDGE_SUMMARY ")]
    assert lines, "no BRIDGE_SUMMARY in the bridge's log:\n" + log.read_text()[-3000:]
    return json.loads(lines[-1].split(" ", 1)[1], parse_constant=no_constant)


def interrupt(proc: subprocess.Popen, timeout_s: float = 10.0) -> int:
    """SIGINT (a clean stop), then SIGKILL if it hangs; the exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout_s)
    return proc.returncode


def leg_lost_naming_why(returncode: int, stderr: str) -> bool:
    """A realtime run that failed only because the leg was lost, and said so: on this 2-core
    machine the bridge stack does not yet hold the leg through a trial in either topology
    (within tens of milliseconds distributed, within seconds composed: docs/hardware.md,
    benchmarks/bench_bridge.py), and a machine stall can starve the reference node of a
    realtime sim run long enough for the controller's watchdog; a test of such a run's
    wiring accepts that outcome."""
    named = "the safety layer latched" in stderr or "the controller zeroed its effort" in stderr
    return returncode == 1 and named and \
        "launch.sh: error: the leg was not under its controller throughout" in stderr
