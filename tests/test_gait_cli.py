"""A user's gait through the commands: ``tuner evaluate`` and ``tuner pso`` (--gait,
--gait-period), the rig emulator and ``ros2_ws/launch.sh``'s preflight. Every bad gait input
exits 2 with one line naming the flag or file, row and value, before any work; a good one
prints where the trial's reference came from; the bundled gait given as data reproduces
Table II."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import tuner.objective
from prosthesis_core.gait import csu_gait as bundled_gait
from tests.gait_files import BAD_FILE_CASES, bad_files, write_function, write_gait
from tuner.__main__ import main

REPO = Path(__file__).resolve().parent.parent
LAUNCH = REPO / "ros2_ws" / "launch.sh"
EXAMPLE = REPO / "data" / "gait" / "examples" / "csu_walk_200hz.csv"
TABLE_KEYS = ("RMSE", "RMSU", "CostE", "CostU", "Cost")


@pytest.fixture(scope="module")
def bad(tmp_path_factory):
    return bad_files(tmp_path_factory.mktemp("bad_gaits"))


@pytest.fixture
def no_rollouts(monkeypatch):
    def forbidden(*args, **kwargs):
        raise AssertionError("a rollout ran before the gait was checked")
    monkeypatch.setattr(tuner.objective, "simulate_batch", forbidden)
    monkeypatch.setattr("tuner.evaluate.simulate", forbidden)


def run_main(argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    captured = capsys.readouterr()
    return exit_info.value.code, captured.out, captured.err


def assert_one_line_naming(err: str, words) -> None:
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    for word in words:
        assert word in lines[0], (word, lines[0])


def tuner_evaluate(*args):
    return subprocess.run([sys.executable, "-m", "tuner", "evaluate", *map(str, args)], cwd=REPO,
                          capture_output=True, text=True, timeout=300, check=False)


def evaluate_json(*args) -> dict:
    proc = tuner_evaluate("--json", *args)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


# --- bad inputs: one line, exit 2, nothing run ------------------------------------------------

@pytest.mark.parametrize("case", BAD_FILE_CASES)
def test_bad_gait_file_exits_2_through_tuner_evaluate(bad, case, capsys, no_rollouts):
    path, words = bad[case]
    code, out, err = run_main(["evaluate", "--json", "--gait", str(path)], capsys)
    assert code == 2 and out == ""
    assert_one_line_naming(err, ["--gait", str(path), *words])


@pytest.mark.parametrize("case", BAD_FILE_CASES)
def test_bad_gait_file_exits_2_through_tuner_pso(bad, case, capsys, no_rollouts, tmp_path):
    path, words = bad[case]
    out_file = tmp_path / "gains.yaml"
    code, out, err = run_main(["pso", "--gait", str(path), "--out", str(out_file)], capsys)
    assert code == 2 and out == ""
    assert_one_line_naming(err, ["--gait", str(path), *words])
    assert not out_file.exists()


@pytest.mark.processes  # launch.sh / the rig emulator (make test-fast skips it)
@pytest.mark.parametrize("case", BAD_FILE_CASES)
def test_bad_gait_file_exits_2_through_the_launch_preflight(bad, case, tmp_path):
    path, words = bad[case]
    proc = subprocess.run(["bash", str(LAUNCH), "--gait", str(path), "--bag", str(tmp_path / "never")],
                          capture_output=True, text=True, timeout=120, cwd=REPO,
                          env={**os.environ, "PYTHON": sys.executable})
    assert proc.returncode == 2 and proc.stdout == ""
    assert_one_line_naming(proc.stderr, ["launch.sh: --gait", str(path), *words])
    assert not (tmp_path / "never").exists()


@pytest.mark.processes  # launch.sh / the rig emulator (make test-fast skips it)
@pytest.mark.parametrize("case", ["binary", "degrees", "10 s gap"])
def test_bad_gait_file_exits_2_through_the_rig_emulator(bad, case):
    path, words = bad[case]
    proc = subprocess.run([sys.executable, "-m", "rig_emulator", "--port", "0", "--gait", str(path)],
                          capture_output=True, text=True, timeout=120, cwd=REPO)
    assert proc.returncode == 2 and "listening" not in proc.stdout
    assert_one_line_naming(proc.stderr, ["--gait", str(path), *words])


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    """4.5 s of the bundled gait at 1 kHz with dq, ddq: 3.76 strides, not whole ones."""
    path = tmp_path_factory.mktemp("walk") / "walk.csv"
    return write_gait(path, bundled_gait(), np.arange(4501) / 1000.0, "q,dq,ddq")


@pytest.mark.parametrize(("args", "words"), [
    (["--gait-period", "0"], ["--gait-period", "'0'"]),
    (["--gait-period", "-1"], ["--gait-period", "'-1'"]),
    (["--gait-period", "nan"], ["--gait-period", "'nan'"]),
    (["--gait-period", "abc"], ["--gait-period", "'abc'"]),
    (["--gait-period", "1.2"], ["--gait-period needs --gait"]),
    (["--walk", "--gait-period", "5"], ["--gait", "walk.csv", "5 s is longer than the file"]),
    (["--walk", "--gait-period", "0.05"], ["--gait", "walk.csv", "shorter than 0.2 s"]),
    (["--walk", "--duration", "10"], ["--gait", "walk.csv", "does not close on itself", "q3 jumps by"]),
])
def test_bad_gait_period_and_runs_the_file_cannot_serve_exit_2(args, words, walk, capsys, no_rollouts):
    argv = [str(walk) if a == "--walk" else a for a in args]
    if "--walk" in args:
        argv.insert(argv.index(str(walk)), "--gait")
    code, out, err = run_main(["evaluate", *argv], capsys)
    assert code == 2 and out == ""
    assert "Traceback" not in err
    for word in words:
        assert word in err, (word, err)


@pytest.mark.processes  # launch.sh / the rig emulator (make test-fast skips it)
def test_launch_refuses_a_gait_period_without_a_gait_or_a_number(tmp_path):
    env = {**os.environ, "PYTHON": sys.executable}
    for args, words in ((["--gait-period", "1.2"], "needs --gait"),
                        (["--gait-period", "x", "--gait", str(EXAMPLE)], "--gait-period must be")):
        proc = subprocess.run(["bash", str(LAUNCH), *args, "--bag", str(tmp_path / "never")],
                              capture_output=True, text=True, timeout=60, cwd=REPO, env=env)
        assert proc.returncode == 2 and words in proc.stderr


# --- the bundled gait given as data: Table II within 1 % ------------------------------------------

@pytest.fixture(scope="module")
def default_run():
    return evaluate_json()


def files_of_the_bundled_gait(directory: Path) -> dict[str, tuple[Path, list[str]]]:
    gait = bundled_gait()
    period = gait.period_s
    strides = np.arange(int(round(3.5 * period * 1000)) + 1) / 1000.0  # 3.5 strides, 4.19 s
    one = int(round(period * 1000))
    return {
        "3.5 strides, q": (write_gait(directory / "q.csv", gait, strides, "q"), []),
        "3.5 strides, q dq ddq": (write_gait(directory / "qdd.csv", gait, strides, "q,dq,ddq"), []),
        "3.5 strides at 100 Hz": (write_gait(directory / "q100.csv", gait, strides[::10], "q"), []),
        "one stride, looped": (write_gait(directory / "loop.csv", gait, np.arange(one) * (period / one)), []),
        "3.76 strides, --gait-period": (
            write_gait(directory / "walk.csv", gait, np.arange(4501) / 1000.0, "q,dq,ddq"),
            ["--gait-period", repr(period)]),
    }


@pytest.mark.parametrize("case", ["3.5 strides, q", "3.5 strides, q dq ddq", "3.5 strides at 100 Hz",
                                  "one stride, looped", "3.76 strides, --gait-period"])
def test_the_bundled_gait_as_a_file_gives_table_ii_within_1_percent(tmp_path, default_run, case):
    path, extra = files_of_the_bundled_gait(tmp_path)[case]
    ours = evaluate_json("--gait", path, *extra)
    assert ours["diverged"] is False
    for key in TABLE_KEYS:
        np.testing.assert_allclose(ours[key], default_run[key], rtol=0.01, err_msg=key)
    assert ours["gait"]["file"] == str(path)
    assert ours["gait"]["looped"] is (case in ("one stride, looped", "3.76 strides, --gait-period"))


# --- provenance: every trial says where its reference came from ---------------------------------

def test_evaluate_prints_the_gait_provenance(tmp_path, default_run):
    t = np.arange(4001) / 1000.0
    path = write_function(tmp_path / "lab.csv", t, "q,dq")
    table = tuner_evaluate("--gait", path)
    assert table.returncode == 0, table.stderr
    gait_line = next(line for line in table.stdout.splitlines() if line.startswith("  gait: "))
    for word in (str(path), "4001 samples over 4 s", "1000 Hz", "q, dq", "followed as given",
                 "covers the run to 3.999 s", "quintic Hermite", "residual at the file's samples"):
        assert word in gait_line, (word, gait_line)
    out = evaluate_json("--gait", path)
    assert out["gait"]["file"] == str(path) and out["gait"]["samples"] == 4001
    assert out["gait"]["looped"] is False and out["gait"]["period_s"] is None
    assert out["gait"]["residual_max"] == [0.0, 0.0, 0.0]
    assert out["Cost"] != default_run["Cost"]  # the file's gait, not the bundled one
    bundled = default_run["gait"]
    assert bundled["looped"] is True and bundled["harmonics"] == 8
    assert bundled["period_s"] == pytest.approx(1.1962, abs=1e-4)
    assert bundled["residual_rms"] == pytest.approx([1.16e-3, 6.94e-3, 11.9e-3], rel=0.01)


def test_pso_reports_the_gait(tmp_path, capsys):
    code = main(["pso", "--population", "4", "--iterations", "1", "--duration", "0.2", "--json",
                 "--gait", str(EXAMPLE), "--out", str(tmp_path / "gains.yaml")])
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    assert out["gait"]["file"] == str(EXAMPLE) and out["gait"]["looped"] is False
    code = main(["pso", "--population", "4", "--iterations", "1", "--duration", "0.2",
                 "--gait", str(EXAMPLE), "--gait-period", "1.1962", "--out", str(tmp_path / "g2.yaml")])
    text = capsys.readouterr().out
    assert code == 0 and "gait: " in text and "looped, period 1.1962 s (the gait period given)" in text
    assert "--gait-period 1.1962" in (tmp_path / "g2.yaml").read_text()  # the reproduce line


def test_launch_preflight_prints_the_provenance(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "stack_common.preflight", "--gait", str(EXAMPLE),
                           "--duration", "10", "--gait-period", "1.1962"],
                          capture_output=True, text=True, timeout=60, cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    rate, info = proc.stdout.splitlines()
    assert rate == "1000" and info.startswith(str(EXAMPLE)) and "looped, period 1.1962 s" in info


# --- the worked example of the README and docs/reproduction.md ----------------------------------

def example_text() -> str:
    """How data/gait/examples/csu_walk_200hz.csv is made: 4.5 s of the bundled gait at 200 Hz."""
    gait = bundled_gait()
    t = np.arange(901) / 200.0
    q = gait.at(t)[:, :3]
    rows = (f"{tk:.3f},{a:.9f},{b:.9f},{c:.9f}\n" for tk, (a, b, c) in zip(t, q, strict=True))
    return "t,q1,q2,q3\n" + "".join(rows)


def test_the_example_file_is_the_bundled_gait_sampled():
    assert EXAMPLE.read_text() == example_text()


def test_the_worked_example_commands(default_run):
    followed = evaluate_json("--gait", EXAMPLE)
    assert followed["gait"]["looped"] is False and "cubic spline" in followed["gait"]["interpolation"]
    np.testing.assert_allclose(followed["Cost"], default_run["Cost"], rtol=1e-3)
    refused = tuner_evaluate("--gait", EXAMPLE, "--duration", "10")
    assert refused.returncode == 2 and "does not close on itself" in refused.stderr
    looped = evaluate_json("--gait", EXAMPLE, "--duration", "10", "--gait-period", "1.1962")
    assert looped["gait"]["looped"] is True and looped["gait"]["harmonics"] == 23
    assert max(looped["gait"]["residual_rms"]) < 1e-5


# --- study specs take their gaits by the same rules -------------------------------------------

def test_a_study_spec_follows_a_gait_covering_its_longest_trial(walk, tmp_path):
    """4.5 s of walking serves trials of 1 and 4 s as given; a 10 s trial would need it looped."""
    import yaml

    from prosthesis_core.gait import SampledGait
    from prosthesis_core.stability import gait_positions
    from tuner.study_spec import StudySpecError, load_spec

    spec_file = tmp_path / "spec.yaml"
    spec_file.write_text(yaml.safe_dump({"axes": {"gait": [str(walk), "default"], "duration_s": [1.0, 4.0]}}))
    spec = load_spec(spec_file)
    assert isinstance(spec.gaits[0], SampledGait) and spec.gaits[1].provenance.looped
    assert gait_positions(spec.gaits[0]).shape == (1125, 3)  # the whole file, every 4 ms
    spec_file.write_text(yaml.safe_dump({"axes": {"gait": [str(walk)], "duration_s": [10.0]}}))
    with pytest.raises(StudySpecError, match=r"axes.gait\[0\]: .*does not close on itself"):
        load_spec(spec_file)
