"""The physical ranges of the core's parameter dataclasses (prosthesis_core.bounds) and the
gains files that go through them: a value of the wrong type (a bool is not 1.0, text is not
a number), non-finite or out of its range is refused, naming the key; a valid one is used
as given."""

from __future__ import annotations

import math
from dataclasses import fields

import numpy as np
import pytest

from prosthesis_core.bounds import RATE_HZ, SCALE, SUBSTEPS, Bound, NotANumber, bound_of
from prosthesis_core.closed_loop import ClosedLoopSettings
from prosthesis_core.controller import PAPER_GAINS, ControllerGains
from prosthesis_core.gains_file import (
    ALL_KEYS,
    PARAMETER_BOUNDS,
    ControllerNodeSettings,
    ParameterFileError,
    load_parameters,
    parameters_from_mapping,
)
from prosthesis_core.impedance import ImpedanceModel
from prosthesis_core.params import LegParams, TreadmillParams
from prosthesis_core.plant import PlantConfig

BOUNDED = (LegParams, TreadmillParams, ImpedanceModel, ControllerNodeSettings, PlantConfig)


def test_every_numeric_field_of_the_parameter_dataclasses_has_a_bound():
    for cls in BOUNDED + (ControllerGains,):
        for f in fields(cls):
            if f.type in ("bool", "str"):
                continue
            bound = f.metadata.get("bound")
            assert isinstance(bound, Bound), f"{cls.__name__}.{f.name}"
            assert bound.why and bound.high > bound.low


def test_every_gains_file_key_but_the_boolean_has_a_bound():
    assert set(PARAMETER_BOUNDS) == set(ALL_KEYS) - {"use_sim_time"}


@pytest.mark.parametrize("cls", (LegParams, TreadmillParams))
def test_a_unit_slip_of_1000_is_refused_for_every_leg_and_belt_field(cls):
    for f in fields(cls):
        with pytest.raises(ValueError, match=rf"{cls.__name__}\.{f.name}\b"):
            cls(**{f.name: f.default * 1000.0})


def test_the_robustness_studys_largest_scale_keeps_every_leg_field_in_range():
    leg = LegParams().scaled(SCALE.high, geometry=True)
    assert leg.m1 == pytest.approx(10 * LegParams().m1)
    LegParams().scaled(SCALE.low, geometry=True)


@pytest.mark.parametrize("value, kind", [(True, NotANumber), ("2.0", NotANumber), (None, NotANumber),
                                         (math.nan, ValueError), (math.inf, ValueError),
                                         (0.0, ValueError), (-1.0, ValueError), (1e300, ValueError)])
def test_a_bound_refuses_non_numbers_non_finite_and_out_of_range(value, kind):
    bound = Bound(0.0, 10.0, "s", "a reason", low_open=True)
    with pytest.raises(kind, match="timeout"):
        bound.check("timeout", value)


def test_a_bound_refusal_is_a_value_error_too_and_says_the_range_and_why():
    bound = Bound(0.0, 10.0, "s", "the reason given", low_open=True)
    with pytest.raises(ValueError, match=r"0 < value <= 10 s \(the reason given\), got 11"):
        bound.check("t", 11)
    with pytest.raises(ValueError):  # NotANumber is a ValueError: callers refuse it the same way
        bound.check("t", True)


def test_a_bound_keeps_valid_values_as_given():
    assert Bound(0.0, 10.0, "s", "r").check("t", 3) == 3.0
    assert SUBSTEPS.check("substeps", 4) == 4
    with pytest.raises(NotANumber, match="substeps"):
        SUBSTEPS.check("substeps", 4.0)
    vector = Bound(0.0, 10.0, "", "r", length=3)
    assert vector.check("v", np.array([1.0, 2.0, 3.0])) == (1.0, 2.0, 3.0)
    with pytest.raises(ValueError, match="v must have 3 entries"):
        vector.check("v", [1.0, 2.0])
    with pytest.raises(NotANumber, match=r"v\[1\]"):
        vector.check("v", [1.0, True, 3.0])
    with pytest.raises(NotANumber, match="list of 3"):
        vector.check("v", "1,2,3")


def test_the_rate_substeps_and_scale_ranges_guard_the_offline_loop():
    for kwargs, word in (({"rate_hz": 1e12}, "rate_hz"), ({"substeps": 10**8}, "substeps"),
                         ({"scale": 1e6}, "scale"), ({"scale": 0.0}, "scale")):
        with pytest.raises(ValueError, match=word):
            ClosedLoopSettings(**kwargs)
    assert PlantConfig(RATE_HZ.high, SUBSTEPS.high).substeps == 1000


def gains_file(tmp_path, body: str):
    path = tmp_path / "gains.yaml"
    path.write_text("controller_node:\n  ros__parameters:\n" + body)
    return path


@pytest.mark.parametrize("line, words", [
    ("    Kd: [true, true, true]\n", r"Kd\[0\] must be a number.*got True"),
    ("    lambda: [100.0, false, 100.0]\n", r"lambda\[1\] must be a number"),
    ("    Kd: 1.0e+300\n", "Kd must be a list of 3 numbers"),
    ("    Kd: [1.0e+300, 100.0, 100.0]\n", r"Kd\[0\] must satisfy 0 < value <= 10000"),
    ("    Kd: 1e300\n", r"Kd must be a list.*text, not a number"),
    ("    Kd: ['100', '100', '100']\n", r"Kd\[0\] must be a number.*'100'"),
    ("    mu: [0.01, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01, 0.0]\n", r"mu\[7\] must satisfy 1e-06 <= value"),
    ("    phi: [0.5, .nan, 0.5]\n", r"phi\[1\] must be finite"),
    ("    impedance_mass: [10.0, 0.0, 10.0]\n", r"impedance_mass\[1\] must satisfy 0 < value"),
    ("    impedance_stiffness: heavy\n", "impedance_stiffness must be a list of 3 numbers"),
    ("    effort_limit: [1.0e+300, 1.0, 1.0]\n", r"effort_limit\[0\] must satisfy"),
    ("    rate_hz: 500000.0\n", "rate_hz must satisfy 1 <= value <= 10000 Hz"),
    ("    rate_hz: true\n", "rate_hz must be a number"),
    ("    state_timeout_s: 1.0e+9\n", "state_timeout_s must satisfy 0 < value <= 10 s"),
    ("    use_sim_time: 1\n", "use_sim_time must be true or false"),
    ("    adaptation_bound: 1.0\n", "adaptation_bound must satisfy 0 <= value <= 0.9"),
    ("    adaptation_bound: -0.5\n", "adaptation_bound must satisfy 0 <= value <= 0.9"),
    ("    adaptation_bound: .nan\n", "adaptation_bound must be finite"),
    ("    adaptation_bound: [0.5]\n", "adaptation_bound must be a number"),
])
def test_a_gains_file_with_a_bad_value_is_refused_naming_the_file_and_key(tmp_path, line, words):
    path = gains_file(tmp_path, line)
    with pytest.raises(ParameterFileError, match=words) as info:
        load_parameters(path)
    assert str(path) in str(info.value)


def test_a_gains_file_with_integers_is_used_as_given(tmp_path):
    params = load_parameters(gains_file(tmp_path, "    Kd: [89, 117, 103]\n    rate_hz: 1000\n"))
    assert params.gains.Kd == PAPER_GAINS.Kd and params.node["rate_hz"] == 1000.0


def test_the_bounds_of_the_gains_file_are_the_dataclasses_own():
    assert PARAMETER_BOUNDS["lambda"] is bound_of(ControllerGains, "lam")
    assert PARAMETER_BOUNDS["rate_hz"] is RATE_HZ is bound_of(PlantConfig, "rate_hz")
    with pytest.raises(ParameterFileError, match="unknown parameter"):
        parameters_from_mapping({"kd": [1.0, 1.0, 1.0]})
