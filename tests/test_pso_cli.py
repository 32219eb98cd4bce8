"""``python -m tuner pso``: bad options exit 2 before any rollout; a small run writes the
gains file, its history and plot, and the files feed ``tuner evaluate``."""

import io
import json
import re

import numba
import numpy as np
import pytest

import tuner.objective
from prosthesis_core.gains_file import load_parameters
from tuner.__main__ import main
from tuner.pso import PSOOptions
from tuner.pso_cli import generation_progress

SMALL = ["--population", "4", "--iterations", "2", "--duration", "0.2"]


@pytest.fixture(autouse=True)
def restore_threads():
    """--workers sets numba's thread count for the process; give it back."""
    threads = numba.get_num_threads()
    yield
    numba.set_num_threads(threads)


@pytest.fixture
def no_rollouts(monkeypatch):
    def forbidden(*args, **kwargs):
        raise AssertionError("a rollout ran before the options were checked")
    monkeypatch.setattr(tuner.objective, "simulate_batch", forbidden)


@pytest.mark.parametrize("argv, message", [
    (["--population", "1"], "population must be >= 2"),
    (["--population", "many"], "not a whole number"),
    (["--iterations", "0"], "iterations must be >= 1"),
    (["--mu-bounds", "0.01,0.001"], "inverted"),
    (["--kd-bounds", "50,50"], "empty or inverted"),
    (["--lambda-bounds", "50"], "LOW,HIGH"),
    (["--mu-bounds=-1,1"], "> 0"),
    (["--phi1", "1", "--phi2", "1"], "phi1 \\+ phi2 > 4"),
    (["--inertia-damping", "1.5"], "inertia_damping"),
    (["--robust", "--robust-scales", "0.7,-1"], "> 0"),
    (["--workers", "0"], "--workers 0"),
    (["--workers", "1000"], "--workers 1000"),
    (["--rate", "0"], "> 0"),
    (["--boundary-layer", "0"], "> 0"),
    (["--gait", "/nonexistent/gait.csv"], "gait"),
    (["--command-delay", "0,0"], "repeats a delay"),
    (["--command-delay", "0,-1"], ">= 0"),
])
def test_bad_options_exit_2_before_any_rollout(argv, message, tmp_path, capsys, no_rollouts):
    out = tmp_path / "gains.yaml"
    with pytest.raises(SystemExit) as exit_info:
        main(["pso", *argv, "--out", str(out)])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert re.search(message, err), err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("out, message", [
    ("missing_dir/gains.yaml", "does not exist"),
    ("gains.txt", ".yaml or .yml"),
    ("is_a_dir.yaml", "is a directory"),
])
def test_unusable_out_exits_2(out, message, tmp_path, capsys, no_rollouts):
    (tmp_path / "is_a_dir.yaml").mkdir()
    with pytest.raises(SystemExit) as exit_info:
        main(["pso", *SMALL, "--out", str(tmp_path / out)])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


def test_out_is_required(capsys, no_rollouts):
    with pytest.raises(SystemExit) as exit_info:
        main(["pso", *SMALL])
    assert exit_info.value.code == 2
    assert "--out" in capsys.readouterr().err


def run_json(argv, capsys):
    assert main(["pso", *argv, "--json"]) == 0
    captured = capsys.readouterr()
    return json.loads(captured.out), captured.err


def test_small_run_writes_gains_history_and_plot(tmp_path, capsys):
    out = tmp_path / "tuned.yaml"
    summary, err = run_json([*SMALL, "--seed", "5", "--out", str(out)], capsys)
    assert err == ""  # no progress bar with --json
    for key in ("initial_best_cost", "best_cost", "history", "gains", "rollouts", "wall_s"):
        assert key in summary
    assert summary["rollouts"] == 8 and len(summary["history"]) == 2
    assert summary["history"][0] == summary["initial_best_cost"] >= summary["best_cost"]
    assert summary["history"][-1] == summary["best_cost"]
    assert set(summary["gains"]) == {"Kd", "lambda", "mu", "phi", "adaptation_bound"}
    assert summary["gains"]["adaptation_bound"] == 0.0  # the PSO tunes the paper's unbounded law

    gains = load_parameters(out).gains
    assert gains.to_dict() == summary["gains"]
    vector, options = gains.as_vector(), PSOOptions()
    assert np.all(vector >= options.lower) and np.all(vector <= options.upper)
    history = np.genfromtxt(tmp_path / "tuned_history.csv", delimiter=",", names=True)
    assert history["best_cost"].tolist() == summary["history"]
    assert history["rollouts"].tolist() == [4, 8]
    assert (tmp_path / "tuned_convergence.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # The file feeds tuner evaluate, whose single rollout reproduces the best cost.
    assert main(["evaluate", "--gains", str(out), "--duration", "0.2", "--json"]) == 0
    evaluated = json.loads(capsys.readouterr().out)
    assert evaluated["Cost"] == pytest.approx(summary["best_cost"], rel=1e-6)


def test_same_seed_same_result(tmp_path, capsys):
    first, _ = run_json([*SMALL, "--seed", "11", "--out", str(tmp_path / "a.yaml")], capsys)
    second, _ = run_json([*SMALL, "--seed", "11", "--workers", "1", "--out", str(tmp_path / "b.yaml")],
                         capsys)
    third, _ = run_json([*SMALL, "--seed", "12", "--out", str(tmp_path / "c.yaml")], capsys)
    assert first["gains"] == second["gains"] and first["history"] == second["history"]
    assert first["gains"] != third["gains"]


def test_robust_run_covers_every_scale(tmp_path, capsys):
    summary, _ = run_json([*SMALL, "--robust", "--out", str(tmp_path / "r.yaml")], capsys)
    assert summary["scales"] == [0.7, 1.0, 1.3] and summary["aggregate"] == "worst"
    assert summary["rollouts"] == 4 * 2 * 3
    # a diverged case has no Cost: the search weighed it by its penalty
    worst = max(row["penalty"] if row["diverged"] else row["cost"] for row in summary["best_per_scale"])
    assert worst == pytest.approx(summary["best_objective"], rel=1e-12)
    for row in summary["best_per_scale"]:
        assert (row["cost"] is None) == row["diverged"] == (row["penalty"] is not None)
    assert (summary["best_cost"] is None) == summary["best_diverged"]


def test_command_delays_are_each_part_of_the_objective(tmp_path, capsys):
    out = tmp_path / "d.yaml"
    summary, _ = run_json([*SMALL, "--command-delay", "0,1", "--out", str(out)], capsys)
    assert summary["command_delays"] == [0, 1]
    assert summary["rollouts"] == 4 * 2 * 2
    rows = summary["best_per_scale"]
    assert [(r["scale"], r["command_delay"]) for r in rows] == [(1.0, 0), (1.0, 1)]
    worst = max(r["penalty"] if r["diverged"] else r["cost"] for r in rows)
    assert worst == pytest.approx(summary["best_objective"], rel=1e-12)
    assert "--command-delay 0,1" in out.read_text()  # the reproduce line


class Terminal(io.StringIO):
    def isatty(self):
        return True


def test_progress_bar_only_on_a_terminal_and_not_with_json(tmp_path, capsys, monkeypatch):
    terminal = Terminal()
    monkeypatch.setattr("sys.stderr", terminal)
    assert main(["pso", *SMALL, "--out", str(tmp_path / "p.yaml")]) == 0
    text = terminal.getvalue()
    assert text.count("\r") == 2 and "2/2" in text and "best " in text and text.endswith("\n")
    assert "cost" in capsys.readouterr().out

    terminal = Terminal()
    monkeypatch.setattr("sys.stderr", terminal)
    assert main(["pso", *SMALL, "--json", "--out", str(tmp_path / "q.yaml")]) == 0
    assert terminal.getvalue() == ""

    pipe = io.StringIO()  # not a terminal
    monkeypatch.setattr("sys.stderr", pipe)
    assert main(["pso", *SMALL, "--out", str(tmp_path / "s.yaml")]) == 0
    assert pipe.getvalue() == ""


def test_progress_bar_shows_the_best_cost():
    from tuner.pso import Generation

    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    stream = Terminal()
    show = generation_progress(stream, total=4)
    show(Generation(2, 3.14159, 4.0, 0.7, 20))
    bar = "#" * 15 + "-" * 15
    assert stream.getvalue().startswith(f"\rpso [{bar}]  50 % 2/4 generations  best 3.1416  rollouts 20")
    show(Generation(4, 3.1, 4.0, 0.7, 40))
    assert stream.getvalue().endswith("\n") and stream.getvalue().count("\n") == 1
    assert generation_progress(io.StringIO(), total=4) is None  # a log or a pipe: no line


def test_interrupt_writes_nothing(tmp_path, capsys, monkeypatch):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt
    monkeypatch.setattr(tuner.objective, "simulate_batch", interrupted)
    assert main(["pso", *SMALL, "--out", str(tmp_path / "i.yaml")]) == 130
    assert "interrupted" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_a_best_that_diverged_is_no_result_anywhere(tmp_path, capsys):
    """At scale 0.1 every particle diverges: the best's objective is a penalty, never a Cost."""
    argv = ["--population", "4", "--iterations", "1", "--duration", "0.2", "--robust", "--robust-scales",
            "0.1,1", "--out", str(tmp_path / "g.yaml")]
    assert main(["pso", *argv, "--json"]) == 0

    def refuse(constant):
        raise AssertionError(f"{constant} is not JSON")
    summary = json.loads(capsys.readouterr().out, parse_constant=refuse)
    assert summary["best_diverged"] is True and summary["best_cost"] is None
    assert summary["best_objective"] > 0
    diverged = [row for row in summary["best_per_scale"] if row["diverged"]]
    assert [row["scale"] for row in diverged] == [0.1] and diverged[0]["cost"] is None
    assert "no result: the best particle diverged" in (tmp_path / "g.yaml").read_text()
    assert main(["pso", *argv]) == 0
    text = capsys.readouterr().out
    assert text.startswith("PSO robust: no result: the best particle diverged (search penalty")
    assert "scale 0.1: DIVERGED, no Cost" in text
    assert "cost" not in text.splitlines()[0].lower().replace("no cost", "")
