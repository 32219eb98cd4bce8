"""``python -m tuner evaluate``: JSON output, the readable table, and bad flags (exit 2)."""

from __future__ import annotations

import contextlib
import io
import json
import math
import types
from pathlib import Path

import pytest

from prosthesis_core.closed_loop import ClosedLoopSettings, simulate
from prosthesis_core.controller import ControllerGains
from prosthesis_core.gains_file import ControllerParameters, dump_parameters, load_parameters
from prosthesis_core.impedance import ImpedanceModel
from tuner.__main__ import main as tuner_main

KEYS = {"RMSE", "RMSU", "CostE", "CostU", "Cost", "diverged", "diverged_at", "rate_hz", "scale",
        "duration_s"}


def evaluate(*args: str) -> types.SimpleNamespace:
    """``python -m tuner evaluate ARGS`` in this process (an exception would fail the test as a
    traceback would; tests/test_analysis.py runs the real command)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = tuner_main(["evaluate", *map(str, args)])
        except SystemExit as exc:
            code = exc.code
    return types.SimpleNamespace(returncode=code, stdout=out.getvalue(), stderr=err.getvalue())


def evaluate_json(*args: str) -> dict:
    proc = evaluate("--json", *args)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 1, proc.stdout  # one JSON object, nothing else on stdout
    return json.loads(lines[0])


def test_json_has_the_documented_keys_and_matches_the_core(csu_gait):
    out = evaluate_json("--duration", "0.3", "--scale", "1.1")
    assert set(out) >= KEYS
    assert len(out["RMSE"]) == 6 and len(out["RMSU"]) == 3
    assert all(isinstance(v, float) and math.isfinite(v) for v in out["RMSE"] + out["RMSU"])
    assert out["diverged"] is False and out["diverged_at"] is None
    assert (out["rate_hz"], out["scale"], out["duration_s"]) == (1000.0, 1.1, 0.3)
    assert out["Cost"] == pytest.approx(out["CostE"] + out["CostU"], rel=1e-12)
    core = simulate(settings=ClosedLoopSettings(duration_s=0.3, scale=1.1), gait=csu_gait)
    assert out["Cost"] == pytest.approx(core.table.cost, rel=1e-12)
    assert out["RMSE"] == pytest.approx(list(core.table.rmse), rel=1e-12)


def test_json_reports_the_pinned_divergence():
    out = evaluate_json("--scale", "0.7", "--duration", "0.5")
    assert out["diverged"] is True
    assert 0.0 < out["diverged_at"] < 0.1


def test_rate_substeps_and_x0_flags_reach_the_trial(csu_gait):
    out = evaluate_json("--duration", "0.05", "--rate", "2000", "--x0", "paper", "--substeps", "2")
    assert out["rate_hz"] == 2000.0 and out["duration_s"] == 0.05
    settings = ClosedLoopSettings(duration_s=0.05, rate_hz=2000.0, x0="paper", substeps=2)
    core = simulate(settings=settings, gait=csu_gait)
    assert out == json.loads(json.dumps(core.summary()))  # the paper's x0 diverges: the same nulls
    default = simulate(settings=ClosedLoopSettings(duration_s=0.05, rate_hz=2000.0), gait=csu_gait)
    assert default.summary() != core.summary()


def test_readable_table_prints():
    proc = evaluate("--duration", "0.2")
    assert proc.returncode == 0, proc.stderr
    text = proc.stdout
    for label in ("RMSE1", "RMSE6", "RMSU1", "RMSU3", "CostE", "CostU", "Cost", "stable"):
        assert label in text
    with pytest.raises(json.JSONDecodeError):
        json.loads(text)


def test_gains_yaml_round_trips(tmp_path, csu_gait):
    gains = ControllerGains(Kd=(70.0, 100.0, 120.0), lam=(60.0, 80.0, 140.0),
                            mu=(0.002, 0.003, 0.004, 0.005, 0.006, 0.007, 0.008, 0.009), phi=(0.4, 0.5, 0.6))
    impedance = ImpedanceModel(mass=(12.0, 9.0, 8.0))
    params = ControllerParameters(gains=gains, impedance=impedance)
    path = tmp_path / "tuned.yaml"
    dump_parameters(params, path, comment="written by the test\nsecond line")
    assert path.read_text().startswith("# written by the test\n# second line\n")
    loaded = load_parameters(path)
    assert loaded.gains == gains and loaded.impedance == impedance and loaded.node == params.node
    out = evaluate_json("--gains", str(path), "--duration", "0.3")
    core = simulate(gains, ClosedLoopSettings(duration_s=0.3), csu_gait, impedance=impedance)
    assert out["Cost"] == pytest.approx(core.table.cost, rel=1e-12)
    paper = evaluate_json("--duration", "0.3")
    assert paper["Cost"] != out["Cost"]  # the file's gains were really used


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


@pytest.mark.parametrize(("args", "words"), [
    (["--rate", "-1"], ["--rate", "-1"]),
    (["--rate", "0"], ["--rate"]),
    (["--scale", "0"], ["--scale", "0"]),
    (["--scale", "nan"], ["--scale"]),
    (["--duration", "abc"], ["--duration", "abc"]),
    (["--substeps", "0"], ["--substeps"]),
    (["--gains", "missing.yaml"], ["missing.yaml"]),
    (["--x0", "standing"], ["--x0"]),
    (["--frobnicate"], ["--frobnicate"]),
    (["--duration", "1e-6"], ["sample"]),
    (["--command-delay", "-1"], ["--command-delay", ">= 0"]),
    (["--command-delay", "0,1"], ["--command-delay"]),
])
def test_bad_flags_exit_2_with_a_message(args, words):
    proc = evaluate("--json", *args)
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert proc.stdout == ""  # no work, no partial output
    for word in words:
        assert word in proc.stderr


def test_user_gait_file_is_used(tmp_path):
    lines = ["t,q1,q2,q3"]
    for k in range(100):
        t = k / 100
        w = 2 * math.pi * t
        lines.append(f"{t},{0.01 * math.sin(w)},{1.4 + 0.25 * math.cos(w)},{0.6 - 0.5 * math.cos(w)}")
    path = write(tmp_path / "lab.csv", "\n".join(lines) + "\n")
    out = evaluate_json("--gait", str(path), "--duration", "0.3")
    bundled = evaluate_json("--duration", "0.3")
    assert out["diverged"] is False and out["Cost"] != bundled["Cost"]
    table = evaluate("--gait", str(path), "--duration", "0.3")
    assert table.returncode == 0 and str(path) in table.stdout


def test_bad_gait_file_exits_2_naming_the_file(tmp_path):
    bad = write(tmp_path / "bad.csv", "t,q1,q2\n" + "".join(f"{k / 100},0,1\n" for k in range(20)))
    proc = evaluate("--json", "--gait", str(bad))
    assert proc.returncode == 2
    assert str(bad) in proc.stderr and "q3" in proc.stderr
    assert proc.stdout == ""


@pytest.mark.parametrize(("name", "text", "word"), [
    ("unknown.yaml", "controller_node:\n  ros__parameters:\n    Kp: [1, 2, 3]\n", "Kp"),
    ("negative.yaml", "controller_node:\n  ros__parameters:\n    Kd: [1, -2, 3]\n", "Kd"),
    ("broken.yaml", "controller_node: [unclosed\n", "YAML"),
    ("flat.yaml", "Kd: [1, 2, 3]\n", "controller_node"),
])
def test_bad_gains_files_exit_2(tmp_path, name, text, word):
    path = write(tmp_path / name, text)
    proc = evaluate("--json", "--gains", str(path))
    assert proc.returncode == 2
    assert str(path) in proc.stderr and word in proc.stderr
