"""``tuner pso --scenarios SPEC.yaml``: the objective over a study spec's scenarios (worst
or a quantile, divergence +inf), and the flags that would say the scenarios twice."""

import json
import re

import numpy as np
import pytest
import yaml

import tuner.objective
import tuner.study_backend
from prosthesis_core.controller import PAPER_GAINS
from tuner.__main__ import main
from tuner.study import run_study
from tuner.study_backend import InProcess
from tuner.study_objective import ScenarioObjective, aggregate_costs
from tuner.study_spec import load_spec

SPEC = {"draws": 3, "seed": 2, "axes": {"I3z": {"uniform": [0.6, 1.2]}, "scale": [0.7, 1.0],
                                        "command_delay": [0, 1], "duration_s": 0.3}}
SMALL = ["--population", "4", "--iterations", "2"]


@pytest.fixture
def spec_path(tmp_path):
    path = tmp_path / "scenarios.yaml"
    path.write_text(yaml.safe_dump(SPEC))
    return path


def test_worst_and_quantile_are_order_statistics_with_inf_for_divergence():
    costs = np.array([[3.0, 1.0, 2.0, 4.0], [1.0, np.inf, 2.0, 3.0], [np.inf, np.inf, np.inf, 1.0]])
    assert aggregate_costs(costs, "worst").tolist() == [4.0, np.inf, np.inf]
    assert aggregate_costs(costs, "quantile", 0.5).tolist() == [2.0, 2.0, np.inf]
    assert aggregate_costs(costs, "quantile", 0.75).tolist() == [3.0, 3.0, np.inf]
    assert aggregate_costs(costs, "quantile", 0.25).tolist() == [1.0, 1.0, 1.0]  # 3 of 4 diverged
    assert aggregate_costs(costs, "quantile", 1.0).tolist() == aggregate_costs(costs, "worst").tolist()


def test_objective_costs_are_the_study_costs_of_those_gains(spec_path):
    spec = load_spec(spec_path)
    objective = ScenarioObjective(spec)
    cost, diverged = objective.per_case(PAPER_GAINS.as_vector())
    study = run_study(spec, InProcess())  # the spec's gains are the paper's by default
    assert np.array_equal(diverged[0], study.results.diverged)
    assert np.array_equal(cost[0][~diverged[0]], study.results.cost[~study.results.diverged])
    assert np.all(np.isinf(cost[0][diverged[0]]))
    assert diverged.any() and not diverged.all()  # the paper's gains fail at 0.7 with low I3z
    assert objective.rollouts == spec.scenarios == 12
    assert objective(PAPER_GAINS.as_vector()).tolist() == [np.inf]


def test_objective_refuses_a_bad_aggregate(spec_path):
    spec = load_spec(spec_path)
    with pytest.raises(ValueError, match="aggregate"):
        ScenarioObjective(spec, "mean")
    with pytest.raises(ValueError, match="quantile must be in"):
        ScenarioObjective(spec, "quantile", 0.0)
    with pytest.raises(ValueError, match="aggregate is 'worst'"):
        ScenarioObjective(spec, "worst", 0.5)


def test_a_small_scenario_run_writes_the_gains_and_nulls_for_inf(spec_path, tmp_path, capsys):
    out = tmp_path / "g.yaml"
    assert main(["pso", *SMALL, "--scenarios", str(spec_path), "--json", "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out, parse_constant=lambda c: pytest.fail(c))
    assert summary["rollouts"] == 4 * 2 * 12 and summary["scenarios"] == str(spec_path)
    assert summary["aggregate"] == "worst" and summary["best_per_scale"] is None
    # Every random particle diverges on the 0.7 plant: worst case inf, reported as null.
    assert summary["best_cost"] is None and summary["best_cost_infinite"] is True
    assert summary["best_scenarios"]["scenarios"] == 12
    assert out.read_text().startswith("# Tuned by the paper's PSO (tuner pso), robust (worst of the 12")
    assert "--scenarios" in out.read_text()
    assert main(["pso", *SMALL, "--scenarios", str(spec_path), "--quantile", "0.25",
                 "--json", "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["aggregate"] == "quantile" and summary["quantile"] == 0.25
    assert summary["best_cost"] is not None and summary["best_cost"] < 9.0


@pytest.fixture
def no_rollouts(monkeypatch):
    def forbidden(*args, **kwargs):
        raise AssertionError("a rollout ran before the options were checked")
    monkeypatch.setattr(tuner.objective, "simulate_batch", forbidden)
    monkeypatch.setattr(tuner.study_backend, "run_chunk", forbidden)


@pytest.mark.parametrize("argv, message", [
    (["--rate", "1000"], "--rate and --scenarios are exclusive"),
    (["--duration", "4"], "--duration and --scenarios are exclusive"),
    (["--robust"], "--robust and --scenarios are exclusive"),
    (["--robust-scales", "0.7,1"], "--robust-scales and --scenarios are exclusive"),
    (["--command-delay", "0,1"], "--command-delay and --scenarios are exclusive"),
    (["--gait", "x.csv"], "--gait and --scenarios are exclusive"),
    (["--x0", "desired"], "--x0 and --scenarios are exclusive"),
    (["--substeps", "4"], "--substeps and --scenarios are exclusive"),
    (["--scale-geometry"], "--scale-geometry and --scenarios are exclusive"),
    (["--aggregate", "mean"], "--aggregate mean and --scenarios"),
    (["--quantile", "0"], "quantile in \\(0, 1\\]|> 0"),
    (["--quantile", "1.5"], "quantile in \\(0, 1\\]"),
])
def test_flags_that_say_the_scenarios_twice_exit_2(argv, message, spec_path, tmp_path, capsys, no_rollouts):
    with pytest.raises(SystemExit) as info:
        main(["pso", *SMALL, "--scenarios", str(spec_path), *argv, "--out", str(tmp_path / "g.yaml")])
    assert info.value.code == 2
    assert re.search(message, capsys.readouterr().err)
    assert not (tmp_path / "g.yaml").exists()


@pytest.mark.parametrize("argv, message", [
    (["--quantile", "0.9"], "--quantile needs --scenarios"),
    (["--scheduler", "local:2", "--workers", "1"], "--workers sets this process's numba threads"),
    (["--scheduler", "here"], "not local, local:N or a scheduler address"),
    (["--chunk-size", "0"], ">= 1"),
    (["--scenarios", "/nonexistent/spec.yaml"], "--scenarios: .*cannot read"),
])
def test_bad_scheduler_and_scenario_flags_exit_2(argv, message, tmp_path, capsys, no_rollouts):
    with pytest.raises(SystemExit) as info:
        main(["pso", *SMALL, *argv, "--out", str(tmp_path / "g.yaml")])
    assert info.value.code == 2
    assert re.search(message, capsys.readouterr().err)


def test_a_bad_scenario_spec_exits_2_naming_the_key(tmp_path, capsys, no_rollouts):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump({"axes": {"I3z": {"uniform": [1.2, 0.6]}}, "draws": 2, "seed": 0}))
    with pytest.raises(SystemExit) as info:
        main(["pso", *SMALL, "--scenarios", str(path), "--out", str(tmp_path / "g.yaml")])
    assert info.value.code == 2
    assert "axes.I3z.uniform: is empty or inverted" in capsys.readouterr().err


def test_aggregate_worst_may_be_said_beside_scenarios(spec_path, tmp_path, capsys):
    assert main(["pso", *SMALL, "--iterations", "1", "--scenarios", str(spec_path), "--aggregate", "worst",
                 "--json", "--out", str(tmp_path / "g.yaml")]) == 0
    assert json.loads(capsys.readouterr().out)["aggregate"] == "worst"
