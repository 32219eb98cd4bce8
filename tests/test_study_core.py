"""The core pieces a robustness study stands on: per-parameter plant factors through the
one model, batches of given plants, and the sampled-data margin over many positions."""

import dataclasses

import numpy as np
import pytest

from prosthesis_core.closed_loop import ClosedLoopSettings, simulate, simulate_batch
from prosthesis_core.controller import PAPER_GAINS
from prosthesis_core.model import matrices
from prosthesis_core.params import FACTOR_FIELDS, UNCERTAIN_FIELDS, LegParams
from prosthesis_core.stability import (
    gait_positions,
    mass_matrices,
    sampled_loop_gain,
    sampled_loop_gains,
    worst_sampled_loop_gain,
)

SHORT = ClosedLoopSettings(duration_s=0.3)


def test_with_factors_scales_each_parameter_by_its_own_factor():
    leg = LegParams()
    factors = {"m2": 0.8, "I3z": 1.25, "b": 0.5}
    plant = leg.with_factors(factors)
    for name in dataclasses.asdict(leg):
        expected = getattr(leg, name) * factors.get(name, 1.0)
        assert getattr(plant, name) == expected, name


def test_scaled_is_with_factors_of_one_factor_bit_for_bit():
    leg = LegParams()
    assert leg.scaled(0.7) == leg.with_factors({n: 0.7 for n in UNCERTAIN_FIELDS})
    assert leg.scaled(1.3, geometry=True) == leg.with_factors({n: 1.3 for n in FACTOR_FIELDS})
    # A factor of exactly 1 leaves the parameter's bits as they are.
    assert leg.with_factors({n: 1.0 for n in FACTOR_FIELDS}) == leg


@pytest.mark.parametrize("factors, message", [
    ({"g": 2.0}, "no factor for \\['g'\\]"),
    ({"mass": 1.0}, "no factor for"),
    ({"m1": 0.0}, "factor.m1 must be > 0"),
    ({"I2z": float("nan")}, "factor.I2z must be finite"),
    ({"c3": True}, "factor.c3 must be a number"),
])
def test_with_factors_refuses_what_is_no_plant(factors, message):
    with pytest.raises((ValueError, TypeError), match=message):
        LegParams().with_factors(factors)


def test_batch_of_given_plants_equals_each_single_rollout(csu_gait):
    """A plant off in every parameter by its own amount: the batch row is the single trial."""
    rng = np.random.default_rng(3)
    plants = [LegParams().with_factors(dict(zip(UNCERTAIN_FIELDS, rng.uniform(0.7, 1.3, 9), strict=True)))
              for _ in range(3)]
    gains = np.tile(PAPER_GAINS.as_vector(), (3, 1))
    batch = simulate_batch(gains, settings=SHORT, gait=csu_gait, plants=plants)
    for plant, table, at in zip(plants, batch.tables, batch.diverged_at, strict=True):
        one = simulate_batch(gains[:1], settings=SHORT, gait=csu_gait, plants=[plant])
        assert one.tables[0] == table
        assert np.array_equal(one.diverged_at, [at], equal_nan=True)
    # A scaled plant given as a plant reproduces simulate() at that scale exactly.
    scaled = simulate_batch(gains[:1], settings=SHORT, gait=csu_gait, plants=[LegParams().scaled(0.9)])
    assert scaled.tables[0] == simulate(PAPER_GAINS, dataclasses.replace(SHORT, scale=0.9), csu_gait).table


def test_row_results_do_not_depend_on_the_batch_around_them(csu_gait):
    rng = np.random.default_rng(5)
    plants = [LegParams().with_factors({"I3z": k, "m3": 1.0 / k}) for k in rng.uniform(0.6, 1.4, 5)]
    gains = np.tile(PAPER_GAINS.as_vector(), (5, 1))
    whole = simulate_batch(gains, settings=SHORT, gait=csu_gait, plants=plants)
    for i in range(5):
        alone = simulate_batch(gains[i:i + 1], settings=SHORT, gait=csu_gait, plants=plants[i:i + 1])
        assert alone.tables[0] == whole.tables[i]


def test_simulate_batch_wants_plants_as_scales_or_plants(csu_gait):
    gains = PAPER_GAINS.as_vector()[None, :]
    with pytest.raises(ValueError, match="one of the two"):
        simulate_batch(gains, [1.0], SHORT, csu_gait, plants=[LegParams()])
    with pytest.raises(ValueError, match="one of the two"):
        simulate_batch(gains, settings=SHORT, gait=csu_gait)
    with pytest.raises(ValueError, match="1 LegParams"):
        simulate_batch(gains, settings=SHORT, gait=csu_gait, plants=[LegParams(), LegParams()])


def test_batched_margin_equals_the_margin_at_each_position(csu_gait):
    positions = gait_positions(csu_gait)
    assert positions.shape == (int(csu_gait.period_s * 250), 3)
    plant, model = LegParams().scaled(0.7), LegParams()
    each = sampled_loop_gains(PAPER_GAINS, plant, model, positions, 1e-3)
    for k in (0, 17, len(positions) - 1):
        m_true, *_ = matrices(positions[k], np.zeros(3), plant.as_array())
        m_model, *_ = matrices(positions[k], np.zeros(3), model.as_array())
        derivative = m_model @ np.diag(PAPER_GAINS.lam) + np.diag(np.array(PAPER_GAINS.Kd) / 0.5)
        expected = np.max(np.linalg.eigvals(1e-3 * np.linalg.solve(m_true, derivative)).real)
        assert each[k] == pytest.approx(expected, rel=1e-12)
        assert sampled_loop_gain(PAPER_GAINS, plant, model, positions[k], 1e-3) == each[k]
    worst = worst_sampled_loop_gain(PAPER_GAINS, plant, model, positions, 1e-3,
                                    model_mass=mass_matrices(model, positions))
    assert worst == np.max(each)
