"""Study specs: every bad key or value is refused naming it; the scenarios are seeded,
each drawn axis on its own stream, and crossed with the grid in a fixed order."""

from pathlib import Path

import numpy as np
import pytest
import yaml

from tuner.study_spec import AXES, FACTOR_AXES, StudySpecError, load_spec, spec_from_mapping

REPO = Path(__file__).resolve().parent.parent
ROBUST = str(REPO / "ros2_ws" / "config" / "pso_robust_gains.yaml")


def spec(tmp_path, document):
    path = tmp_path / "spec.yaml"
    path.write_text(yaml.safe_dump(document))
    return load_spec(path)


MC = {"draws": 4, "seed": 1, "axes": {"m1": {"uniform": [0.7, 1.3]}}}


@pytest.mark.parametrize("document, message", [
    ({"gain": "paper"}, "unknown key\\(s\\) \\['gain'\\]"),
    ({"axes": {"mass": [1.0]}}, "axes: unknown axis/axes \\['mass'\\]"),
    ({"axes": {"m1": [0.7, -1.0]}}, "axes.m1\\[1\\]: must be > 0"),
    ({"axes": {"m1": [0.7, 0.7]}}, "axes.m1: repeats a value"),
    ({"axes": {"m1": []}}, "axes.m1: must be a non-empty list"),
    ({"axes": {"m1": [True]}}, "axes.m1\\[0\\]: must be a number"),
    ({"axes": {"m1": ["heavy"]}}, "axes.m1\\[0\\]: must be a number"),
    ({"axes": {"m1": [float("nan")]}}, "axes.m1\\[0\\]: must be finite"),
    ({"axes": {"m1": {"linspace": [0.7, 1.3, 1]}}}, "axes.m1.linspace\\[2\\]: must be >= 2"),
    ({"axes": {"m1": {"linspace": [1.3, 0.7, 5]}}}, "inverted"),
    ({"axes": {"m1": {"gauss": [1, 0.1]}}, "draws": 2, "seed": 0}, "axes.m1: expected one of"),
    ({"axes": {"m1": {"uniform": [0.7, 1.3], "seed": 3}}, "draws": 2, "seed": 0},
     "axes.m1: unknown key\\(s\\) \\['seed'\\]"),
    ({"axes": {"m1": {"uniform": [1.3, 0.7]}}, "draws": 2, "seed": 0},
     "axes.m1.uniform: is empty or inverted"),
    ({"axes": {"m1": {"uniform": [0.0, 1.3]}}, "draws": 2, "seed": 0}, "axes.m1.uniform\\[0\\]: must be > 0"),
    ({"axes": {"m1": {"normal": [1.0, 0.1]}}, "draws": 2, "seed": 0}, "normal needs within"),
    ({"axes": {"m1": {"normal": [1.0, 0.1], "within": [1.1, 1.3]}}, "draws": 2, "seed": 0},
     "must contain the mean"),
    ({"axes": {"command_delay": {"uniform": [0, 2]}}, "draws": 2, "seed": 0},
     "command_delay takes a list of values or choice"),
    ({"axes": {"command_delay": [0, 1.5]}}, "axes.command_delay\\[1\\]: must be a whole number"),
    ({"axes": {"command_delay": [-1]}}, "axes.command_delay\\[0\\]: must be >= 0"),
    ({"axes": {"rate_hz": [0]}}, "axes.rate_hz\\[0\\]: must be > 0"),
    ({"axes": {"rate_hz": [1.0], "duration_s": [0.4]}}, "at least one sample"),
    ({"axes": {"gait": ["/nonexistent/gait.csv"]}}, "axes.gait\\[0\\]: .*no such file"),
    ({"axes": {"m1": {"uniform": [0.7, 1.3]}}, "seed": 0}, "draws: missing"),
    ({"axes": {"m1": {"uniform": [0.7, 1.3]}}, "draws": 3}, "seed: missing"),
    ({"draws": 3}, "draws: no axis is drawn"),
    ({"seed": 3}, "seed: no axis is drawn"),
    ({**MC, "draws": 0}, "draws: must be >= 1"),
    ({**MC, "draws": True}, "draws: must be a whole number"),
    ({**MC, "seed": -1}, "seed: must be >= 0"),
    ({"substeps": 0}, "substeps: must be >= 1"),
    ({"x0": "here"}, "x0: must be one of"),
    ({"scale_geometry": "yes"}, "scale_geometry: must be true or false"),
    ({"gains": "nothing.yaml"}, "gains.nothing: .*cannot read"),
    ({"gains": [ROBUST, ROBUST]}, "two entries have the same label"),
    ({"gains": []}, "at least one gains set"),
    ({"gains": {"a": 3}}, "gains.a: must be 'paper' or a parameter file"),
    ({**MC, "map": ["m1"]}, "map: must be two different axes"),
    ({**MC, "map": ["m1", "m1"]}, "map: must be two different axes"),
    ({**MC, "map": ["m1", "knee"]}, "map: 'knee' is not an axis"),
    ({**MC, "map": ["m1", "m2"]}, "map: axis 'm2' does not vary"),
    ({"description": 3}, "description: must be text"),
    ({"axes": {"m1": {"linspace": [0.5, 2.0, 10000]}, "m2": {"linspace": [0.5, 2.0, 10000]}}},
     "more than"),
])
def test_bad_spec_is_refused_naming_the_key(tmp_path, document, message):
    with pytest.raises(StudySpecError, match=message) as info:
        spec(tmp_path, document)
    assert str(tmp_path / "spec.yaml") in str(info.value)


def test_unreadable_and_non_mapping_specs(tmp_path):
    with pytest.raises(StudySpecError, match="cannot read"):
        load_spec(tmp_path / "missing.yaml")
    (tmp_path / "bad.yaml").write_text("axes: [unclosed")
    with pytest.raises(StudySpecError, match="not valid YAML"):
        load_spec(tmp_path / "bad.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(StudySpecError, match="expected a mapping"):
        load_spec(tmp_path / "list.yaml")


def test_defaults_are_one_nominal_paper_trial(tmp_path):
    s = spec(tmp_path, {})
    assert s.rollouts == 1 and s.draws == 1 and s.seed is None and s.map_axes is None
    assert [g.label for g in s.gains] == ["paper"]
    t = s.scenario_table()
    assert t.factors.tolist() == [[1.0] * 9]
    trial = (t.scale[0], t.command_delay[0], t.rate_hz[0], t.duration_s[0], t.gait[0])
    assert trial == (1.0, 0, 1000.0, 4.0, 0)


def test_gains_labels_and_files_relative_to_the_spec(tmp_path):
    (tmp_path / "g").mkdir()
    (tmp_path / "g" / "robust.yaml").write_text((REPO / "ros2_ws/config/pso_robust_gains.yaml").read_text())
    listed = spec(tmp_path, {"gains": ["paper", "g/robust.yaml"]})
    assert [g.label for g in listed.gains] == ["paper", "robust"]
    labelled = spec(tmp_path, {"gains": {"mine": "g/robust.yaml"}})
    assert labelled.gains[0].label == "mine" and labelled.gains[0].gains == listed.gains[1].gains


def test_grid_order_is_the_axes_order_last_fastest_draws_innermost(tmp_path):
    s = spec(tmp_path, {"draws": 2, "seed": 0, "axes": {
        "command_delay": [0, 1, 2], "m2": [0.8, 1.2], "I3z": {"uniform": [0.7, 1.3]}}})
    assert s.scenarios == 12 and [a.name for a in s.grid_axes if a.varies] == ["m2", "command_delay"]
    t = s.scenario_table()
    m2 = t.factors[:, FACTOR_AXES.index("m2")]
    assert m2.tolist() == [0.8] * 6 + [1.2] * 6
    assert t.command_delay.tolist() == [0, 0, 1, 1, 2, 2] * 2
    assert t.draw.tolist() == [0, 1] * 6
    i3z = t.factors[:, FACTOR_AXES.index("I3z")]
    assert np.array_equal(i3z[::2], np.full(6, i3z[0])) and i3z[0] != i3z[1]  # same population per cell
    rows = s.plant_rows()
    assert rows.shape == (4, 3)
    for row in rows:  # one plant, each delay
        assert t.command_delay[row].tolist() == [0, 1, 2]
        assert len({tuple(t.factors[i]) for i in row}) == 1 and len(set(t.draw[row])) == 1


def test_draws_are_seeded_and_each_axis_has_its_own_stream(tmp_path):
    base = {"draws": 500, "seed": 7, "axes": {"m1": {"uniform": [0.7, 1.3]}}}
    one = spec(tmp_path, base).scenario_table()
    assert np.array_equal(one.factors, spec(tmp_path, base).scenario_table().factors)
    other_seed = spec(tmp_path, {**base, "seed": 8}).scenario_table()
    assert not np.array_equal(one.factors[:, 0], other_seed.factors[:, 0])
    wider = spec(tmp_path, {**base, "axes": {**base["axes"], "b": {"uniform": [0.5, 1.5]}}}).scenario_table()
    assert np.array_equal(wider.factors[:, 0], one.factors[:, 0])  # adding b leaves m1's draws
    assert one.factors[:, 0].min() >= 0.7 and one.factors[:, 0].max() <= 1.3


def test_distributions_stay_in_their_range(tmp_path):
    s = spec(tmp_path, {"draws": 2000, "seed": 3, "axes": {
        "c2": {"normal": [1.0, 0.2], "within": [0.8, 1.1]}, "c3": {"loguniform": [0.5, 2.0]},
        "rate_hz": {"choice": [500, 1000]}, "command_delay": {"choice": [0, 2]}}})
    t = s.scenario_table()
    c2, c3 = t.factors[:, FACTOR_AXES.index("c2")], t.factors[:, FACTOR_AXES.index("c3")]
    # truncated normal: mean = 1 + 0.2 (φ(-1) - φ(0.5)) / (Φ(0.5) - Φ(-1)) = 0.9587
    assert c2.min() >= 0.8 and c2.max() <= 1.1 and abs(np.mean(c2) - 0.9587) < 0.01
    assert c3.min() >= 0.5 and c3.max() <= 2.0 and abs(np.median(c3) - 1.0) < 0.05  # log-uniform
    assert set(t.rate_hz.tolist()) == {500.0, 1000.0} and set(t.command_delay.tolist()) == {0, 2}
    assert s.plant_rows().shape == (2000, 1)  # a drawn delay: one delay per plant


def test_map_defaults_to_the_first_two_varying_axes(tmp_path):
    s = spec(tmp_path, {"draws": 2, "seed": 0, "axes": {"I3z": {"uniform": [0.7, 1.3]},
                                                        "command_delay": [0, 1], "m2": [1.0, 1.1]}})
    assert s.map_axes == ("m2", "I3z") and list(AXES).index("m2") < list(AXES).index("I3z")
    chosen = spec_from_mapping({"draws": 2, "seed": 0, "map": ["I3z", "command_delay"],
                                "axes": {"I3z": {"uniform": [0.7, 1.3]}, "command_delay": [0, 1]}},
                               tmp_path / "x.yaml")
    assert chosen.map_axes == ("I3z", "command_delay")


def test_the_example_study_is_a_valid_spec():
    s = load_spec(REPO / "data" / "studies" / "example.yaml")
    assert [g.label for g in s.gains] == ["paper", "robust"]
    assert s.axes["command_delay"].values == (0, 1, 2)
    assert all(s.axes[a].distribution == "uniform" for a in FACTOR_AXES)
    assert 200 <= s.rollouts <= 1000

