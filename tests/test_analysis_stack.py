"""End to end: bags recorded by the running ROS stack (ros2_ws/launch.sh, lockstep) analysed offline.

A lockstep run drops, duplicates and shifts no sample, so the bag's Table II equals
``tuner evaluate`` at the same settings. ROS domain ids 70-79 are this file's.
"""

from __future__ import annotations

import json
import math
import os
import pty
import select
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
LAUNCH = REPO / "ros2_ws" / "launch.sh"
ROBUSTNESS = REPO / "ros2_ws" / "robustness.sh"
PAPER_GAINS = REPO / "ros2_ws" / "config" / "paper_gains.yaml"
ROBUST_GAINS = REPO / "ros2_ws" / "config" / "pso_robust_gains.yaml"

pytestmark = [pytest.mark.skipif(not LAUNCH.exists(), reason="ros2_ws/launch.sh not present"),
              pytest.mark.processes]


def run(cmd, timeout):
    proc = subprocess.run([str(c) for c in cmd], cwd=REPO, capture_output=True, text=True, timeout=timeout)
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    return proc


def launch(bag: Path, domain: int, *extra, duration="0.5"):
    proc = run([LAUNCH, "--duration", duration, "--mode", "lockstep", "--bag", bag,
                "--domain-id", domain, *extra], timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    return proc


@pytest.fixture(scope="module")
def lockstep_bag(tmp_path_factory):
    bag = tmp_path_factory.mktemp("stack") / "lockstep"
    launch(bag, 70)
    return bag


@pytest.mark.parametrize("effort", ["command", "applied"])
def test_lockstep_bag_equals_tuner_evaluate(lockstep_bag, effort):
    ours = run([sys.executable, "-m", "analysis", "report", lockstep_bag, "--json", "--effort", effort],
               timeout=120)
    assert ours.returncode == 0, ours.stderr
    got = json.loads(ours.stdout)
    tuner = run([sys.executable, "-m", "tuner", "evaluate", "--json", "--duration", "0.5",
                 "--gains", PAPER_GAINS], timeout=120)
    want = json.loads(tuner.stdout)
    assert set(got) == set(want)
    for key in ("RMSE", "RMSU"):
        for g, w in zip(got[key], want[key], strict=True):
            assert math.isclose(g, w, rel_tol=1e-9), (key, got[key], want[key])
    for key in ("CostE", "CostU", "Cost"):
        assert math.isclose(got[key], want[key], rel_tol=1e-9), key
    assert got["diverged"] is False and got["diverged_at"] is None
    assert got["rate_hz"] == want["rate_hz"]
    assert math.isclose(got["duration_s"], want["duration_s"])
    for key in ("scale", "substeps", "scale_geometry", "x0"):
        assert got[key] in (want[key], None), key  # None: the bag does not record it (see docs/analysis.md)


def test_lockstep_bag_figures(lockstep_bag, tmp_path):
    proc = run([sys.executable, "-m", "analysis", "report", lockstep_bag, "--plots", tmp_path], timeout=180)
    assert proc.returncode == 0, proc.stderr
    assert len(list(tmp_path.glob("fig*.png"))) == 6 and (tmp_path / "report.md").exists()


def run_on_a_terminal(cmd, timeout):
    """``cmd`` with its stderr on a pseudo-terminal (stdout captured): what a user at a shell sees."""
    main, terminal = pty.openpty()
    try:
        proc = subprocess.Popen([str(c) for c in cmd], cwd=REPO, stdout=subprocess.PIPE, stderr=terminal,
                                stdin=subprocess.DEVNULL, text=True)
        os.close(terminal)
        seen = bytearray()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if not select.select([main], [], [], min(1.0, deadline - time.monotonic()))[0]:
                if proc.poll() is not None:
                    break
                continue
            try:
                chunk = os.read(main, 4096)
            except OSError:  # the terminal closed: nothing holds it any more
                break
            if not chunk:
                break
            seen += chunk
        stdout, _ = proc.communicate(timeout=max(deadline - time.monotonic(), 1.0))
    finally:
        os.close(main)
    return proc.returncode, stdout, seen.decode(errors="replace")


def test_robustness_study_reports_the_diverging_paper_gains(tmp_path):
    """The paper's gains at 1 kHz: the −30 % plant runs away within ~15 ms (a pinned finding).
    On a terminal the runs and the analysis show their progress."""
    code, _, terminal = run_on_a_terminal([ROBUSTNESS, "--out", tmp_path, "--duration", "0.2",
                                           "--domain-id", "71"], timeout=900)
    assert code == 0, terminal[-3000:]
    assert "Traceback" not in terminal
    for run in ("[#--] run 1/3, scale 1.0", "[##-] run 2/3, scale 0.7", "[###] run 3/3, scale 1.3"):
        assert run in terminal, run
    assert "analysis [3/3] scale_1.3 [" in terminal and "100 %" in terminal
    text = (tmp_path / "robustness.md").read_text()
    assert "| Cost" in text and "paper Δ −30 %" in text
    assert "diverged at 0.01" in text  # the −30 % column
    assert len(list(tmp_path.glob("fig*.png"))) == 6


@pytest.mark.skipif(not ROBUST_GAINS.exists(), reason="no robust gains file yet")
def test_robustness_study_with_robust_gains(tmp_path):
    proc = run([ROBUSTNESS, "--gains", ROBUST_GAINS, "--out", tmp_path, "--duration", "0.2",
                "--domain-id", "72"], timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "\r" not in proc.stderr  # no progress line in a log
    text = (tmp_path / "robustness.md").read_text()
    assert "diverged at" not in text.split("## Runs")[0]


def test_robustness_bad_flags(tmp_path):
    for args in (["--duration", "-1"], ["--gains", tmp_path / "none.yaml"], ["--bogus"],
                 ["--domain-id", "x"]):
        proc = run([ROBUSTNESS, *args], timeout=60)
        assert proc.returncode == 2 and "robustness.sh:" in proc.stderr, args
