"""``python -m tuner study`` in this process: each row is the core's own rollout, the
results do not depend on the chunking, the outputs say what happened (no NaN), and a
bad flag exits 2 before any rollout."""

import csv
import io
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml

import tuner.study_backend
from prosthesis_core.closed_loop import ClosedLoopSettings, simulate, simulate_batch
from prosthesis_core.controller import PAPER_GAINS
from prosthesis_core.gains_file import ControllerParameters, dump_parameters
from prosthesis_core.params import LegParams
from prosthesis_core.stability import gait_positions, worst_sampled_loop_gain
from tuner.__main__ import main
from tuner.study import CSV_COLUMNS, Progress, run_study
from tuner.study_backend import InProcess
from tuner.study_spec import FACTOR_AXES, load_spec

REPO = Path(__file__).resolve().parent.parent
ROBUST = str(REPO / "ros2_ws" / "config" / "pso_robust_gains.yaml")

# Paper and robust gains, 4 drawn plants x delays 0, 1 x two knee-inertia grid values, 0.3 s.
SMALL = {"description": "small", "gains": {"paper": "paper", "robust": ROBUST}, "draws": 4, "seed": 5,
         "axes": {"m3": {"uniform": [0.6, 1.4]}, "I3z": [0.6, 1.2], "command_delay": [0, 1],
                  "scale": {"uniform": [0.6, 1.0]}, "duration_s": 0.3},
         "map": ["scale", "command_delay"]}


def write_spec(tmp_path, document, name="spec.yaml"):
    path = tmp_path / name
    path.write_text(yaml.safe_dump(document))
    return path


def strict_json(text):
    def refuse(constant):
        raise AssertionError(f"{constant} in JSON")
    return json.loads(text, parse_constant=refuse)


def read_rows(path):
    with path.open(newline="") as handle:
        return list(csv.DictReader(handle))


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """The SMALL study through the CLI, with its files."""
    tmp = tmp_path_factory.mktemp("small")
    spec = write_spec(tmp, SMALL)
    out = tmp / "out"
    return spec, out, main(["study", str(spec), "--out", str(out), "--json"])


def test_cli_writes_every_file(small, capsys):
    spec, out, code = small
    assert code == 0
    for name in ("rollouts.csv", "summary.json"):
        assert (out / name).stat().st_size > 0
    for name in ("stability_map.png", "cost_histogram.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temporary file left


def test_each_row_is_the_cores_own_rollout(small, csu_gait):
    spec_path, out, _ = small
    rows = read_rows(out / "rollouts.csv")
    assert len(rows) == 2 * 4 * 2 * 2 and [int(r["rollout"]) for r in rows] == list(range(32))
    assert tuple(rows[0]) == CSV_COLUMNS
    spec = load_spec(spec_path)
    gains = {g.label: g for g in spec.gains}
    positions = gait_positions(csu_gait)
    diverged = 0
    for row in rows:
        entry = gains[row["gains"]]
        scale = float(row["scale"])
        plant = LegParams().with_factors({a: float(row[a]) * scale for a in FACTOR_AXES})
        settings = ClosedLoopSettings(duration_s=0.3, command_delay=int(row["command_delay"]))
        batch = simulate_batch(entry.gains.as_vector()[None, :], settings=settings, gait=csu_gait,
                               phi=entry.gains.phi, impedance=entry.impedance, plants=[plant])
        assert (row["diverged"] == "true") == bool(batch.diverged[0])
        if batch.diverged[0]:
            diverged += 1
            assert row["Cost"] == row["CostE"] == row["RMSE1"] == ""  # no number for a partial trial
            assert float(row["diverged_at"]) == batch.diverged_at[0]
        else:
            assert row["diverged_at"] == ""
            assert float(row["Cost"]) == batch.tables[0].cost  # repr round-trips every bit
            assert [float(row[f"RMSU{j}"]) for j in (1, 2, 3)] == list(batch.tables[0].rmsu)
        margin = worst_sampled_loop_gain(entry.gains, plant, LegParams(), positions, 1e-3)
        assert float(row["max_G"]) == pytest.approx(margin, rel=1e-12)
    assert 0 < diverged < len(rows), "the small study should have both outcomes"


def test_a_scale_study_equals_tuner_evaluate_bit_for_bit(tmp_path, capsys):
    spec = write_spec(tmp_path, {"axes": {"scale": [0.8, 1.15], "duration_s": 0.3}})
    assert main(["study", str(spec), "--out", str(tmp_path / "o"), "--json"]) == 0
    capsys.readouterr()
    rows = read_rows(tmp_path / "o" / "rollouts.csv")
    for row in rows:
        single = simulate(PAPER_GAINS, ClosedLoopSettings(duration_s=0.3, scale=float(row["scale"])))
        assert float(row["Cost"]) == single.table.cost
        assert [float(row[f"RMSE{i}"]) for i in range(1, 7)] == list(single.table.rmse)


def test_a_gains_files_adaptation_bound_is_the_studys_as_tuner_evaluates(tmp_path, capsys):
    """Bounded p̂ in a study is the bounded controller's trial, bit for bit (a heavier leg and
    a fast adaptation reach the bound: unbounded, the same trial differs)."""
    gains = replace(PAPER_GAINS, mu=(1e-3,) * 8, adaptation_bound=0.2)
    dump_parameters(ControllerParameters(gains=gains), tmp_path / "bounded.yaml")
    spec = write_spec(tmp_path, {"gains": "bounded.yaml", "axes": {"scale": [1.3], "duration_s": 1.0}})
    assert main(["study", str(spec), "--out", str(tmp_path / "o"), "--json"]) == 0
    capsys.readouterr()
    [row] = read_rows(tmp_path / "o" / "rollouts.csv")
    settings = ClosedLoopSettings(duration_s=1.0, scale=1.3)
    bounded = simulate(gains, settings).table
    assert float(row["Cost"]) == bounded.cost
    assert [float(row[f"RMSE{i}"]) for i in range(1, 7)] == list(bounded.rmse)
    assert simulate(replace(gains, adaptation_bound=0.0), settings).table.cost != bounded.cost


def test_summary_agrees_with_the_rows_and_has_no_nan(small):
    _, out, _ = small
    summary = strict_json((out / "summary.json").read_text())
    rows = read_rows(out / "rollouts.csv")
    stable = [r for r in rows if r["diverged"] == "false"]
    assert summary["rollouts"] == len(rows) and summary["stable"] == len(stable)
    assert summary["fraction_stable"] == len(stable) / len(rows)
    costs = [float(r["Cost"]) for r in stable]
    worst = summary["worst"]
    assert worst["Cost"] == max(costs) and rows[worst["rollout"]]["Cost"] == repr(max(costs))
    assert summary["cost_percentiles"]["50"] == float(np.percentile(costs, 50))
    assert summary["group_axes"] == ["gains", "command_delay"]
    assert [(g["gains"], g["command_delay"]) for g in summary["groups"]] == [
        ("paper", 0), ("paper", 1), ("robust", 0), ("robust", 1)]
    for group in summary["groups"]:
        mine = [r for r in rows if r["gains"] == group["gains"]
                and int(r["command_delay"]) == group["command_delay"]]
        assert group["rollouts"] == len(mine) == 8
        assert group["stable"] == sum(r["diverged"] == "false" for r in mine)
        if group["stable"] == 0:
            assert group["no_stable_rollouts"] and group["worst"] is None
            assert group["cost_percentiles"] is None
    assert summary["run"]["backend"] == "in-process" and summary["run"]["tasks"] == 2  # one a gains set
    assert summary["study"]["draws"] == 4 and summary["study"]["seed"] == 5
    assert summary["reproduce"].startswith("python -m tuner study ")


def test_results_do_not_depend_on_the_chunk_size(tmp_path):
    spec = load_spec(write_spec(tmp_path, SMALL))
    one = run_study(spec, InProcess(), chunk_rollouts=1)
    many = run_study(spec, InProcess(), chunk_rollouts=1000)
    assert one.tasks == 16 and many.tasks == 2  # a chunk shares its gains and runs both delays
    for name in ("rmse", "rmsu", "cost_e", "cost_u", "cost", "diverged_at", "max_g"):
        assert np.array_equal(getattr(one.results, name), getattr(many.results, name), equal_nan=True), name


def test_a_study_where_everything_diverges_says_so_with_nulls(tmp_path, capsys):
    """x0 = the paper's initial state diverges within milliseconds (docs/tuning.md)."""
    spec = write_spec(tmp_path, {"x0": "paper", "axes": {"scale": [0.9, 1.0], "command_delay": [0, 1],
                                                        "duration_s": 0.1}})
    assert main(["study", str(spec), "--out", str(tmp_path / "o"), "--json"]) == 0
    printed = strict_json(capsys.readouterr().out)
    summary = strict_json((tmp_path / "o" / "summary.json").read_text())
    assert printed["rollouts"] == summary["rollouts"] == 4
    assert summary["stable"] == 0 and summary["fraction_stable"] == 0.0
    assert summary["no_stable_rollouts"] is True
    assert summary["worst"] is None and summary["cost_percentiles"] is None
    assert summary["earliest_divergence"]["diverged_at"] < 0.01
    assert all(r["Cost"] == "" for r in read_rows(tmp_path / "o" / "rollouts.csv"))
    assert (tmp_path / "o" / "cost_histogram.png").exists()


def test_one_varying_axis_gives_no_map_and_says_why(tmp_path, capsys):
    spec = write_spec(tmp_path, {"axes": {"scale": [0.9, 1.0], "duration_s": 0.05}})
    assert main(["study", str(spec), "--out", str(tmp_path / "o"), "--json"]) == 0
    summary = strict_json(capsys.readouterr().out)
    assert summary["files"]["stability_map"] is None
    assert "fewer than two axes vary" in summary["stability_map_note"]
    assert not (tmp_path / "o" / "stability_map.png").exists()


def test_text_output_and_progress(tmp_path, capsys):
    spec = write_spec(tmp_path, {"axes": {"scale": [0.9, 1.0], "command_delay": [0, 1],
                                          "duration_s": 0.05}})
    assert main(["study", str(spec), "--out", str(tmp_path / "o")]) == 0
    captured = capsys.readouterr()
    assert "study: 4 rollouts" in captured.out and "command_delay 1" in captured.out
    assert captured.err == ""  # not a terminal: no progress line
    stream = io.StringIO()
    run_study(load_spec(spec), InProcess(), 1, Progress(stream, 4))
    assert stream.getvalue().count("\r") == 2 and "4/4 rollouts" in stream.getvalue()
    assert stream.getvalue().endswith("\n")


@pytest.fixture
def no_rollouts(monkeypatch):
    def forbidden(*args, **kwargs):
        raise AssertionError("a rollout ran before the flags were checked")
    monkeypatch.setattr(tuner.study_backend, "run_chunk", forbidden)


@pytest.mark.parametrize("argv, message", [
    (["--scheduler", "nowhere"], "not local, local:N or a scheduler address"),
    (["--scheduler", "local:0"], "local:N needs a whole number of workers >= 1"),
    (["--scheduler", "local:two"], "local:N needs"),
    (["--scheduler", "tcp://host:99999"], "not local, local:N or a scheduler address"),
    (["--chunk-size", "0"], ">= 1"),
    (["--chunk-size", "many"], "not a whole number"),
    (["--jsn"], "unrecognized arguments"),
])
def test_bad_flags_exit_2_before_any_rollout(argv, message, tmp_path, capsys, no_rollouts):
    spec = write_spec(tmp_path, {})
    with pytest.raises(SystemExit) as info:
        main(["study", str(spec), "--out", str(tmp_path / "o"), *argv])
    assert info.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_bad_spec_or_out_exits_2_naming_it(tmp_path, capsys, no_rollouts):
    spec = write_spec(tmp_path, {"axes": {"m1": [0]}})
    with pytest.raises(SystemExit) as info:
        main(["study", str(spec), "--out", str(tmp_path / "o")])
    assert info.value.code == 2 and "axes.m1[0]: must be > 0" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    good = write_spec(tmp_path, {}, "good.yaml")
    (tmp_path / "file").write_text("")
    with pytest.raises(SystemExit) as info:
        main(["study", str(good), "--out", str(tmp_path / "file")])
    assert info.value.code == 2 and "is not a directory" in capsys.readouterr().err
    with pytest.raises(SystemExit) as info:
        main(["study", str(tmp_path / "missing.yaml"), "--out", str(tmp_path / "o")])
    assert info.value.code == 2 and "cannot read" in capsys.readouterr().err


def test_an_unreachable_scheduler_exits_2(tmp_path, capsys, no_rollouts):
    """A port nobody listens on (bound, never accepted): refused at once, before any rollout."""
    import socket

    import dask

    with socket.socket() as sock, dask.config.set({"distributed.comm.timeouts.connect": "2s"}):
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
        spec = write_spec(tmp_path, {})
        with pytest.raises(SystemExit) as info:
            main(["study", str(spec), "--out", str(tmp_path / "o"), "--scheduler",
                  f"tcp://127.0.0.1:{port}"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert f"--scheduler tcp://127.0.0.1:{port}: cannot connect" in err


def test_a_cluster_failure_mid_study_is_exit_1_with_the_reason(tmp_path, capsys, monkeypatch):
    """What the command does with a ClusterError (a task failed on the workers, a worker died
    too often): the reason on stderr, exit 1, nothing written. The cluster side of it is in
    tests/test_study_dask.py."""
    import tuner.study
    from tuner.study_backend import ClusterError

    def failing(*args, **kwargs):
        raise ClusterError("the cluster failed: KilledWorker: chunk 3")
    monkeypatch.setattr(tuner.study, "run_study", failing)
    spec = write_spec(tmp_path, {})
    assert main(["study", str(spec), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "study: the cluster failed: KilledWorker: chunk 3; nothing written" in err
    assert not (tmp_path / "o" / "rollouts.csv").exists()


def test_the_example_study_gives_the_figures_in_the_docs(tmp_path, capsys):
    """docs/studies.md shows this run's output: 600 rollouts, and per gains and delay the
    stable counts below."""
    assert main(["study", str(REPO / "data" / "studies" / "example.yaml"), "--out", str(tmp_path),
                 "--json"]) == 0
    summary = strict_json(capsys.readouterr().out)
    assert summary["rollouts"] == 600 and summary["stable"] == 347
    stable = {(g["gains"], g["command_delay"]): g["stable"] for g in summary["groups"]}
    assert stable == {("paper", 0): 99, ("paper", 1): 23, ("paper", 2): 0,
                      ("robust", 0): 100, ("robust", 1): 94, ("robust", 2): 31}
    assert summary["worst"]["rollout"] == 379 and round(summary["worst"]["Cost"], 4) == 3.5760
    docs = (REPO / "docs" / "studies.md").read_text()
    assert "study: 600 rollouts, 347 stable (57.8 %)" in docs
