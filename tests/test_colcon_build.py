"""colcon builds ros2_ws/src into a fresh install space, and the installed executables run
a lockstep trial from it, as a ROS 2 user runs them (``source install/setup.bash``, then the
executables of ``install/<package>/lib/<package>/``), from a directory outside the source
tree. The code and the data files (gains, gait, URDF) must come from the install space.

ROS domain id 161 is this file's.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from analysis.bag import open_bag
from analysis.trial import analyse
from prosthesis_core.closed_loop import ClosedLoopSettings, simulate
from stack_contract import names as n
from tests.foxglove_client import FoxgloveClient

REPO = Path(__file__).resolve().parent.parent
COLCON = Path(sys.executable).parent / "colcon"
SCRIPTS = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
OWNER = {"prosthesis_core": "prosthesis_core", "leg_description": "prosthesis_description",
         "live_view": "prosthesis_description"}  # every other module: prosthesis_nodes
DURATION_S = 0.5

pytestmark = [pytest.mark.skipif(not COLCON.exists(), reason="colcon is not installed (run make)"),
              pytest.mark.processes]  # starts the stack's processes (make test-fast skips it)


def package_of(script: str) -> str:
    return OWNER.get(SCRIPTS[script].split(".")[0], "prosthesis_nodes")


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    """Build, then the environment ``source install/setup.bash`` gives."""
    root = tmp_path_factory.mktemp("colcon")
    out = subprocess.run([str(COLCON), "--log-base", str(root / "log"), "build", "--base-paths",
                          str(REPO / "ros2_ws" / "src"), "--build-base", str(root / "build"),
                          "--install-base", str(root / "install")],
                         cwd=root, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "3 packages finished" in out.stdout
    dump = subprocess.run(["bash", "-c", f"source {root / 'install' / 'setup.bash'} && env -0"],
                          capture_output=True, timeout=60, check=True).stdout
    env = dict(item.split("=", 1) for item in dump.decode().split("\0") if "=" in item)
    env.update(ROS_DOMAIN_ID="161", ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONUNBUFFERED="1",
               PROSTHESIS_DIE_WITH_PARENT="1", RMW_FASTRTPS_PUBLICATION_MODE="SYNCHRONOUS")
    run = root / "run"
    run.mkdir()
    return root / "install", env, run


def executable(install: Path, script: str) -> str:
    package = package_of(script)
    return str(install / package / "lib" / package / script)


def test_every_console_script_is_installed_where_ros2_run_looks(workspace):
    install, _, _ = workspace
    for script in SCRIPTS:
        path = Path(executable(install, script))
        assert path.is_file() and os.access(path, os.X_OK), path
    for package in ("prosthesis_core", "prosthesis_nodes", "prosthesis_description"):
        index = install / package / "share" / "ament_index" / "resource_index" / "packages"
        assert (index / package).is_file()
        assert (install / package / "share" / package / "package.xml").is_file()


def test_code_and_data_come_from_the_install_space(workspace):
    install, env, run = workspace
    probe = ("import sim_node, live_view, prosthesis_core.data_files as d\n"
             "print(sim_node.__file__); print(live_view.__file__)\n"
             "for name in ('gait/gtk_leg2d_rawdata.txt', 'config/paper_gains.yaml', 'config/fastdds.xml',\n"
             "             'urdf/prosthesis_leg.urdf', 'foxglove/prosthesis_leg.json'):\n"
             "    print(d.data_file(name))\n")
    out = subprocess.run([sys.executable, "-c", probe], env=env, cwd=run, capture_output=True, text=True,
                         timeout=120, check=True)
    paths = out.stdout.split()
    assert len(paths) == 7
    for path in paths:
        assert path.startswith(str(install)), path
    assert "/share/prosthesis_nodes/config/paper_gains.yaml" in paths[3]


def start(install, env, run, script: str, *args: str) -> subprocess.Popen:
    log = open(run / f"{script}.log", "w")  # noqa: SIM115 - closed with the process
    return subprocess.Popen([executable(install, script), *args], env=env, cwd=run, stdout=log,
                            stderr=subprocess.STDOUT)


def stop(proc: subprocess.Popen, timeout_s: float = 20.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            return proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
    return proc.wait()


@pytest.fixture(scope="module")
def trial(workspace):
    """recorder, reference, controller, leg_description, live_view and sim from the install space."""
    install, env, run = workspace
    data = install / "prosthesis_nodes" / "share" / "prosthesis_nodes" / "config"
    env = dict(env, FASTRTPS_DEFAULT_PROFILES_FILE=str(data / "fastdds.xml"))
    # Kernels compile on first use into the install space's own cache: once, before the nodes.
    subprocess.run([sys.executable, "-c", "from prosthesis_core.warm_up import load_step_kernels as k; k()"],
                   env=env, cwd=run, check=True, timeout=600)
    bag = run / "bag"
    procs = {
        "recorder": start(install, env, run, "recorder", "--ros-args", "-p", f"bag:={bag}"),
        "reference_node": start(install, env, run, "reference_node", "--ros-args", "-p", "rate_hz:=1000.0",
                                "-p", "use_sim_time:=true", "-p", "wait_for_subscribers:=2"),
        "controller_node": start(install, env, run, "controller_node", "--ros-args", "--params-file",
                                 str(data / "paper_gains.yaml"), "-p", "use_sim_time:=true", "-p",
                                 "wait_for_subscribers:=2", "-p", "state_timeout_s:=2.0", "-p",
                                 "reference_timeout_s:=2.0"),
        # As launch.sh starts them: readers of the streams only once the trial runs, so they
        # never stand in for the recorder a node waits for at start-up.
        "leg_description": start(install, env, run, "leg_description", "--ros-args", "-p",
                                 "start_on_clock:=true", "-p", "use_sim_time:=true"),
        "live_view": start(install, env, run, "live_view", "--ros-args", "-p", "port:=0", "-p",
                           "start_on_clock:=true"),
    }
    sim = start(install, env, run, "sim_node", "--ros-args", "-p", "rate_hz:=1000.0", "-p", "mode:=lockstep",
                "-p", f"duration_s:={DURATION_S}", "-p", "wait_for_subscribers:=2", "-p", "clock_every:=10",
                "-p", "wait_timeout_s:=120.0")
    try:
        sim_code = sim.wait(timeout=300)
        url = None
        deadline = time.monotonic() + 30
        while url is None and time.monotonic() < deadline:
            lines = [line for line in (run / "live_view.log").read_text().splitlines()
                     if line.startswith("live view: ")]
            url = lines[0].split(": ", 1)[1] if lines else None
            time.sleep(0.1)
        description = None
        if url:
            client = FoxgloveClient(url)
            client.subscribe("/robot_description")
            client.pump_until(lambda: client.count("/robot_description") > 0, 10)
            description = client.received.messages.get("/robot_description")
            client.close()
    finally:
        codes = {name: stop(p) for name, p in procs.items() if name != "recorder"}
        codes["recorder"] = stop(procs["recorder"], 60)
        stop(sim)
    logs = {name: (run / f"{name}.log").read_text() for name in [*procs, "sim_node"]}
    assert sim_code == 0, logs["sim_node"]
    return bag, codes, logs, description


def test_a_lockstep_trial_from_the_install_space_equals_the_offline_loop(trial):
    bag, codes, logs, _ = trial
    assert all(code == 0 for code in codes.values()), (codes, logs)
    trial = analyse(open_bag(bag), plot_points=None)
    n_samples = round(DURATION_S * 1000)
    assert trial.completeness.missing == 0 and trial.topic_counts[n.JOINT_STATES] == n_samples
    offline = simulate(settings=ClosedLoopSettings(duration_s=DURATION_S))
    np.testing.assert_array_equal(trial.series["x"], offline.x)
    np.testing.assert_array_equal(trial.series["u"], offline.u)


def test_the_installed_live_view_serves_the_installed_urdf(trial, workspace):
    install = workspace[0]
    description = trial[3]
    assert description, trial[2]["live_view"]
    urdf = (install / "prosthesis_description" / "share" / "prosthesis_description" / "urdf"
            / "prosthesis_leg.urdf").read_text()
    assert urdf.encode() in description[-1][1]  # a std_msgs/String's CDR: length, then the text


@pytest.mark.parametrize("script, args, code, needle", [
    ("rig_emulator", ["--help"], 0, "--port"),
    ("tuner", ["--help"], 0, "evaluate"),
    ("analysis", ["--help"], 0, "report"),
    ("hardware_bridge", [], 2, "rig_port"),  # no rig configured: refused, named
])
def test_the_other_executables_run_from_the_install_space(workspace, script, args, code, needle):
    install, env, run = workspace
    out = subprocess.run([executable(install, script), *args], env=env, cwd=run, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == code, out.stdout + out.stderr
    assert needle in out.stdout + out.stderr
