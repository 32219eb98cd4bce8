"""End to end: ros2_ws/launch.sh for 1 s (the sim and the controller composed in one
process, the default; and every node its own process), then the bag is read back with
readers other than the recorder: ``rosbags`` (rosbag2 Reader, its CDR deserializer and the
bag's own message definitions) and the ``mcap`` package; in both topologies the lockstep
bag equals the offline loop bit for bit. Also: bad options exit 2 before anything starts,
a dying plant makes the script exit non-zero naming it, Ctrl-C still leaves a readable
bag (and a launch that Ctrl-C cannot stop says so), a stalled realtime loop counts every
period it lost, and a refused SCHED_FIFO falls back to normal priority with one warning
line, recorded in the bag.

ROS domain ids 30–39 are this file's.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Reader

from prosthesis_core.closed_loop import ClosedLoopSettings, simulate
from prosthesis_core.cost import TableII
from stack_common import contract as c
from tests.rig_helpers import DELAY_TOLERANT_GAINS_FILE
from tests.ros_helpers import WITHOUT_SYS_NICE, can_drop_sys_nice, processes_on_domain

pytestmark = pytest.mark.processes  # starts the stack's processes (make test-fast skips it)

ROOT = Path(__file__).resolve().parent.parent
LAUNCH = ROOT / "ros2_ws" / "launch.sh"
ENV = {**os.environ, "PYTHON": sys.executable}
WALL_WINDOW_NS: list[int] = []  # the bag fixture's launch: wall clock before and after


def launch(*args, timeout=180):
    return subprocess.run(["bash", str(LAUNCH), *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env=ENV, cwd=ROOT)


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("launch") / "trial"
    started_ns = time.time_ns()
    out = launch("--duration", "1", "--domain-id", 30, "--bag", path)
    assert out.returncode == 0, out.stdout + out.stderr
    WALL_WINDOW_NS.extend((started_ns, time.time_ns()))
    return path, out.stdout


@pytest.fixture(scope="module")
def distributed_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("launch") / "trial"
    out = launch("--duration", "1", "--domain-id", 37, "--bag", path, "--topology", "distributed")
    assert out.returncode == 0, out.stdout + out.stderr
    return path, out.stdout


def test_launch_prints_the_summary(bag):
    _, stdout = bag
    assert "lockstep, plant sim, composed" in stdout
    assert "steps 1000 (lockstep)" in stdout and "real-time factor" in stdout
    assert "Table II from the bag (1000 samples, 0 missing)" in stdout


def test_metadata_yaml_is_rosbag2_version_9(bag):
    path, _ = bag
    meta = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9 and meta["storage_identifier"] == "mcap" and meta["ros_distro"] == "jazzy"
    assert meta["relative_file_paths"] == ["trial_0.mcap"] and (path / "trial_0.mcap").is_file()
    topics = {t["topic_metadata"]["name"]: t for t in meta["topics_with_message_count"]}
    assert set(topics) == {c.resolve(t) for t, _, _ in c.TOPICS}
    js = topics[c.resolve(c.JOINT_STATES)]
    assert js["message_count"] == 1000
    assert js["topic_metadata"]["type"] == "sensor_msgs/msg/JointState"
    assert js["topic_metadata"]["type_description_hash"].startswith("RIHS01_")
    qos = js["topic_metadata"]["offered_qos_profiles"][0]
    assert qos["reliability"] == "reliable" and qos["durability"] == "volatile"
    ref_qos = topics[c.resolve(c.REFERENCE)]["topic_metadata"]["offered_qos_profiles"][0]
    assert ref_qos["durability"] == "transient_local"
    assert meta["message_count"] == sum(t["message_count"] for t in topics.values())


def test_mcap_follows_the_ros2_profile(bag):
    path, _ = bag
    with open(path / "trial_0.mcap", "rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        summary = reader.get_summary()
        assert header.profile == "ros2"
        assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
        assert {ch.message_encoding for ch in summary.channels.values()} == {"cdr"}
        for ch in summary.channels.values():
            profiles = yaml.safe_load(ch.metadata["offered_qos_profiles"])
            assert isinstance(profiles, list) and profiles[0]["reliability"] == "reliable", ch.topic
            assert ch.metadata["topic_type_hash"].startswith("RIHS01_")
        assert {ci.compression for ci in summary.chunk_indexes} == {"zstd"}
        assert summary.statistics.message_count == sum(1 for _ in reader.iter_messages())
        js_schema = next(s for s in summary.schemas.values() if s.name == "sensor_msgs/msg/JointState")
        text = js_schema.data.decode()
        assert "=" * 80 + "\nMSG: std_msgs/Header\n" in text and "MSG: builtin_interfaces/Time" in text
        assert any(m.name == "rosbag2" for m in reader.iter_metadata())


def test_log_times_are_reception_times_in_order_per_topic(bag):
    """The recorder drains in batches; each message keeps the middleware's reception time."""
    path, _ = bag
    first, last = WALL_WINDOW_NS
    newest: dict[str, int] = {}
    with open(path / "trial_0.mcap", "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            assert first <= message.log_time <= last, channel.topic
            assert message.log_time >= newest.get(channel.topic, 0), channel.topic
            newest[channel.topic] = message.log_time
    assert len(newest) == len(c.TOPICS)


def test_times_are_rosbag2s_reception_as_log_time_source_as_publish_time(bag):
    """As rosbag2 (Jazzy) records: log time = reception (what rosbags reads as each message's
    timestamp), publish time = the sender's source timestamp, a little earlier, both wall clock."""
    path, _ = bag
    first, last = WALL_WINDOW_NS
    with open(path / "trial_0.mcap", "rb") as f:
        by_mcap = {(ch.topic, m.log_time, m.data): m.publish_time
                   for _, ch, m in make_reader(f).iter_messages(log_time_order=False)}
    with AnyReader([path]) as reader:
        by_rosbags = [(conn.topic, t, bytes(raw)) for conn, t, raw in reader.messages()]
    assert len(by_rosbags) == len(by_mcap) and all(key in by_mcap for key in by_rosbags)
    delays = np.array([log - by_mcap[(topic, log, data)] for topic, log, data in by_rosbags])
    assert all(first <= publish <= last for publish in by_mcap.values())
    assert delays.min() > 0 and np.median(delays) < 10_000_000  # sent before received, by < 10 ms typically
    assert min(t for _, t, _ in by_rosbags) >= first  # wall time, not the headers' sim time


def test_custom_data_names_files_by_name_and_hash_not_this_machines_paths(bag):
    path, _ = bag
    data = custom_data(path)
    params = ROOT / "ros2_ws" / "config" / "paper_gains.yaml"
    assert data["params"] == "paper_gains.yaml"
    assert data["params_sha256"] == hashlib.sha256(params.read_bytes()).hexdigest()
    assert data["plant"] == "sim" and data["mode"] == "lockstep" and data["rate_hz"] == "1000"
    assert not [v for v in data.values() if "/" in v or str(ROOT) in v]


def custom_data(bag_dir: Path) -> dict:
    meta = yaml.safe_load((bag_dir / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    return meta["custom_data"]


def test_a_composed_stack_records_the_same_trial_settings(tmp_path, bag):
    path, _ = bag
    out = launch("--topology", "single-process", "--duration", "0.2", "--domain-id", 38,
                 "--bag", tmp_path / "composed")
    assert out.returncode == 0, out.stdout + out.stderr
    assert custom_data(tmp_path / "composed") == {**custom_data(path), "duration_s": "0.2",
                                                  "topology": "single-process"}


def test_rosbags_reads_and_decodes_the_bag(bag):
    check_bag_equals_the_offline_loop(bag[0])


def test_distributed_lockstep_bag_equals_the_offline_loop_too(distributed_bag):
    path, stdout = distributed_bag
    assert "lockstep, plant sim, distributed" in stdout
    check_bag_equals_the_offline_loop(path)


def check_bag_equals_the_offline_loop(path: Path) -> None:
    """Read with rosbags: complete, on the contract, and x, GRF bit-identical to the offline
    loop, Table II to 1e-9."""
    with Reader(path) as plain:
        assert plain.message_count == sum(x.msgcount for x in plain.connections)
    with AnyReader([path]) as reader:  # types from the bag's own definitions
        by_topic = {conn.topic: conn for conn in reader.connections}
        counts = {t: conn.msgcount for t, conn in by_topic.items()}
        assert counts[c.resolve(c.JOINT_STATES)] == counts[c.resolve(c.GRF)] == 1000
        # launch.sh's --clock-every 10: samples 0, 10, ..., 990 and the last
        assert counts[c.resolve(c.CLOCK)] == 101
        assert counts[c.resolve(c.CONTROLLER_STATE)] == 1000 and counts[c.resolve(c.COMMANDS)] >= 1000
        assert counts[c.resolve(c.REFERENCE)] >= 1000 and counts[c.resolve(c.DIAGNOSTICS)] >= 3
        states, refs, ctrl, grf = {}, {}, {}, {}
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == c.resolve(c.JOINT_STATES):
                assert list(msg.name) == list(c.JOINT_NAMES)
                k = (msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec) // 10**6
                states[k] = np.concatenate([msg.position, msg.velocity])
            elif conn.topic == c.resolve(c.REFERENCE):
                k = (msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec) // 10**6
                p = msg.points[0]
                refs[k] = np.concatenate([p.positions, p.velocities, p.accelerations])
            elif conn.topic == c.resolve(c.CONTROLLER_STATE):
                assert msg.layout.dim[0].label == c.CONTROLLER_STATE_LABEL
                ctrl[int(round(msg.data[0] * 1000))] = np.array(msg.data)
            elif conn.topic == c.resolve(c.GRF):
                assert msg.header.frame_id == "treadmill" and msg.wrench.force.x <= 0 <= msg.wrench.force.z
                k = (msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec) // 10**6
                grf[k] = (-msg.wrench.force.x, msg.wrench.force.z)
    ks = range(1000)
    x = np.array([states[k] for k in ks])
    r = np.array([refs[k] for k in ks])
    u = np.array([ctrl[k][c.CONTROLLER_STATE_SLICES["u"]] for k in ks])
    offline = simulate(settings=ClosedLoopSettings(duration_s=1.0))
    np.testing.assert_array_equal(x, offline.x)
    np.testing.assert_array_equal(np.array([grf[k] for k in ks]), offline.grf)
    ours, theirs = TableII.from_arrays(x, r, u), offline.table
    np.testing.assert_allclose([*ours.rmse, *ours.rmsu, ours.cost], [*theirs.rmse, *theirs.rmsu, theirs.cost],
                               rtol=1e-9, atol=0)


@pytest.mark.parametrize(("args", "words"), [
    (["--mode", "fast"], "--mode"),
    (["--duration", "-1"], "--duration"),
    (["--duration", "abc"], "--duration"),
    (["--scale", "0"], "--scale"),
    (["--domain-id", "x"], "--domain-id"),
    (["--params", "/nonexistent.yaml"], "--params"),
    (["--gait", "/nonexistent.csv"], "--gait"),
    (["--plant", "/nonexistent/plant"], "--plant"),
    (["--clock-every", "0"], "--clock-every"),
    (["--background-nice", "20"], "--background-nice"),
    (["--cpu-latency", "-1"], "--cpu-latency"),
    (["--cpu-latency", "12345678901"], "--cpu-latency"),
    (["--cpu-latency", "none"], "--cpu-latency"),
    (["--rt-priority", "100"], "--rt-priority"),
    (["--topology", "ring"], "--topology"),
    (["--topology", "composed", "--plant", "/bin/true"], "runs the sim or the hardware bridge in-process"),
    (["--compose"], "--topology single-process"),
    (["--bogus"], "unknown option"),
    (["--duration"], "needs a value"),
])
def test_bad_options_exit_2_before_starting(tmp_path, args, words):
    out = launch(*args, "--bag", tmp_path / "never", timeout=60)
    assert out.returncode == 2, out.stdout + out.stderr
    assert words in out.stderr
    assert not (tmp_path / "never").exists()


@pytest.mark.parametrize("value", ["x", "-1", "33"])
def test_a_bad_plant_extra_readers_exits_2_before_starting(tmp_path, value):
    out = subprocess.run(["bash", str(LAUNCH), "--bag", str(tmp_path / "never")], capture_output=True,
                         text=True, timeout=60, env={**ENV, "PLANT_EXTRA_READERS": value}, cwd=ROOT)
    assert out.returncode == 2, out.stdout + out.stderr
    assert f"PLANT_EXTRA_READERS must be an integer 0..32, got '{value}'" in out.stderr
    assert not (tmp_path / "never").exists()


def unusable_bags(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "old_0.mcap").write_bytes(b"")
    (tmp_path / "a_file").write_text("")
    return {"not empty": (tmp_path / "old", "exists and is not empty"),
            "parent is a file": (tmp_path / "a_file" / "bag", "a_file is not a directory"),
            "not writable": (Path("/sys/prosthesis_bag"), "/sys is not writable")}


@pytest.mark.parametrize("case", ["not empty", "parent is a file", "not writable"])
def test_an_unusable_bag_directory_exits_2_before_any_node_starts(tmp_path, case):
    bag, words = unusable_bags(tmp_path)[case]
    out = launch("--duration", "1", "--domain-id", 37, "--bag", bag, timeout=60)
    assert out.returncode == 2 and out.stdout == "", out.stdout + out.stderr
    assert out.stderr.count("\n") == 1 and out.stderr.startswith("launch.sh: --bag: ")
    assert str(bag) in out.stderr and words in out.stderr, out.stderr


def test_invalid_parameter_file_exits_2(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("controller_node:\n  ros__parameters:\n    Kd: [-1.0, 117.0, 103.0]\n")
    out = launch("--params", bad, "--bag", tmp_path / "never", timeout=60)
    assert out.returncode == 2 and "Kd" in out.stderr
    assert not (tmp_path / "never").exists()


def test_a_dying_plant_fails_the_launch_naming_it(tmp_path):
    plant = tmp_path / "dying_plant.sh"  # dies once the recorder is up (its bag exists)
    plant.write_text(f"#!/bin/sh\nuntil [ -f '{tmp_path}/bag/metadata.yaml' ]; do sleep 0.1; done\n"
                     "sleep 1\necho 'plant: rig lost' >&2\nexit 3\n")
    plant.chmod(0o755)
    out = launch("--plant", plant, "--domain-id", 31, "--bag", tmp_path / "bag")
    assert out.returncode == 1, out.stdout + out.stderr
    assert "plant exited with status 3" in out.stderr and "FAILED: plant" in out.stderr
    assert (tmp_path / "bag" / "metadata.yaml").is_file()  # the bag is still finalised


def test_ctrl_c_stops_all_and_leaves_a_readable_bag(tmp_path):
    proc = subprocess.Popen(["bash", str(LAUNCH), "--duration", "600",
                             "--domain-id", "32", "--bag", str(tmp_path / "bag")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV, cwd=ROOT)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not list(tmp_path.glob("bag/*.mcap")):
            time.sleep(0.2)
        time.sleep(5)  # running
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stdout + stderr
    assert "interrupted" in stderr
    assert "SIGINT ignored" not in stderr
    with AnyReader([tmp_path / "bag"]) as reader:
        counts = {conn.topic: conn.msgcount for conn in reader.connections}
    assert counts[c.resolve(c.JOINT_STATES)] > 100
    # lockstep: every state answered
    assert counts[c.resolve(c.COMMANDS)] >= counts[c.resolve(c.JOINT_STATES)] - 1


def test_started_with_sigint_ignored_it_says_so_and_runs(tmp_path):
    """A background job of a script inherits SIGINT ignored, which bash cannot trap: the
    launch says once that SIGINT will not stop it (SIGTERM will), then runs as asked (one
    started normally does not say it: the Ctrl-C test)."""
    def as_a_background_job() -> None:
        signal.signal(signal.SIGINT, signal.SIG_IGN)

    proc = subprocess.run(["bash", str(LAUNCH), "--duration", "0.2", "--domain-id", "34",
                           "--bag", str(tmp_path / "bag")], capture_output=True, text=True, env=ENV,
                          cwd=ROOT, timeout=180, preexec_fn=as_a_background_job)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert proc.stderr.count("started with SIGINT ignored") == 1, proc.stderr
    assert "SIGTERM will" in proc.stderr
    assert "steps 200 (lockstep)" in proc.stdout


def test_plant_executable_honouring_the_contract_replaces_the_sim(tmp_path):
    plant = tmp_path / "my_plant.sh"
    plant.write_text(f"#!/bin/sh\nexec '{sys.executable}' -m sim_node \"$@\"\n")
    plant.chmod(0o755)
    out = launch("--plant", plant, "--duration", "0.3", "--domain-id", 33, "--bag", tmp_path / "bag")
    assert out.returncode == 0, out.stdout + out.stderr
    assert "steps 300 (lockstep)" in out.stdout and "(300 samples, 0 missing)" in out.stdout


@contextlib.contextmanager
def above_the_stack(priority: int = 60):
    """This thread at SCHED_FIFO ``priority`` (above launch.sh's 50) where it may, normal where not."""
    before = os.sched_getscheduler(0), os.sched_getparam(0)
    with contextlib.suppress(OSError):  # no CAP_SYS_NICE: as prompt as the machine lets it be
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    try:
        yield
    finally:
        os.sched_setscheduler(0, before[0], before[1])


@pytest.mark.parametrize(("topology", "module", "domain"), [("composed", "control_loop", 36),
                                                             ("distributed", "sim_node", 38)])
def test_a_stalled_realtime_plant_counts_every_period_it_lost(tmp_path, topology, module, domain):
    """SIGSTOP the plant's process for 0.3 s: its 1 kHz loop skips the periods that went by
    (it does not replay them) and counts each one as missed, and reports the stall as its
    worst tick. Distributed, the controller meanwhile had no state for 0.3 s: its watchdog
    zeroed the effort and the run fails saying so. Composed, the controller stopped with the
    plant (one process, one loop): no sample went unanswered, the leg never left its
    controller, and the run passes. The delay-tolerant gains: a machine stall as the loop
    starts is caught up by the plant with late commands, which the paper's gains do not
    survive (docs/hardware.md), and the leg must still be in its bounds when the test stops
    the plant."""
    proc = subprocess.Popen(["bash", str(LAUNCH), "--mode", "realtime", "--duration", "3",
                             "--domain-id", str(domain), "--bag", str(tmp_path / "bag"),
                             "--topology", topology, "--params", str(DELAY_TOLERANT_GAINS_FILE)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV, cwd=ROOT)
    try:
        while "logs " not in (line := proc.stdout.readline()):
            assert line, "launch.sh ended before it named its log directory"
        sim_log = Path(line.split("logs ", 1)[1].strip()) / f"{module}.log"
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (sims := processes_on_domain(domain, module)):
            time.sleep(0.01)
        (sim,) = sims
        # Above the stack's SCHED_FIFO 50 while it starts: at normal priority this process
        # saw the loop's first line tens of milliseconds late on a loaded machine, by which
        # time late commands (distributed) had sent the leg out of its bounds.
        with above_the_stack():
            while time.monotonic() < deadline and not (
                    sim_log.exists() and "the 1 kHz loop starts" in sim_log.read_text()):
                time.sleep(0.001)
            # At once: its loop is running (the line is logged after its start), and the leg has
            # not had the time to leave its bounds.
            os.kill(sim, signal.SIGSTOP)
        time.sleep(0.3)
        os.kill(sim, signal.SIGCONT)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    read = subprocess.run([sys.executable, "-m", "recorder.summary", str(tmp_path / "bag"), "--json"],
                          capture_output=True, text=True, cwd=ROOT)
    if topology == "distributed":
        # The plant silent for 0.3 s trips the controller's state watchdog: the run says so
        # and fails (the leg was not under its controller throughout), its bag complete.
        assert proc.returncode == 1, stdout + stderr
        assert "the controller zeroed its effort" in stderr and "no valid state" in stderr, stderr
        assert read.returncode == 4, read.stderr  # the summary's exit for a zeroed effort
    else:
        assert proc.returncode == 0, stdout + stderr
        assert read.returncode == 0, read.stderr
        assert json.loads(read.stdout)["controller"]["zero_effort_events"] == "0"
    summary = json.loads(read.stdout)["sim"]
    assert int(summary["missed_periods"]) >= 290
    assert float(summary["max_tick_lateness_us"]) >= 290_000
    assert float(summary["first_answer_ms"]) > 0  # the hand-shake, reported apart from the loop's latency
    assert "worst tick" in stdout


@pytest.mark.skipif(not can_drop_sys_nice(), reason="needs root and setpriv to take CAP_SYS_NICE away")
def test_refused_real_time_priority_falls_back_with_one_warning_recorded_in_the_bag(tmp_path):
    """Realtime's defaults ask for SCHED_FIFO 50; without CAP_SYS_NICE the kernel refuses: the
    run goes on at normal priority, says so in one line, and the bag's metadata records it."""
    bag = tmp_path / "bag"
    out = subprocess.run([*WITHOUT_SYS_NICE, "bash", str(LAUNCH),
                          "--mode", "realtime", "--duration", "1", "--domain-id", "39", "--bag", str(bag),
                          "--cpu-latency", "off"],
                         capture_output=True, text=True, timeout=180, env=ENV, cwd=ROOT)
    assert out.returncode == 0, out.stdout + out.stderr
    warnings = [line for line in out.stderr.splitlines() if "warning" in line]
    assert len(warnings) == 1, out.stderr
    assert "real-time settings not applied" in warnings[0] and "--rt-priority 50 (" in warnings[0]
    assert "Operation not permitted" in warnings[0]
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["custom_data"]["rt_priority"] == "0"
    assert meta["custom_data"]["rt_refused"] == "rt_priority 50"
    read = subprocess.run([sys.executable, "-m", "recorder.summary", str(bag), "--json"],
                          capture_output=True, text=True, cwd=ROOT, check=True)
    plant = json.loads(read.stdout)["sim"]
    assert plant["loop_priority"] == "normal" and int(plant["steps"]) == 1000
    assert plant["fastdds_priority"] == "normal"  # nothing asked of the kernel: no second line
