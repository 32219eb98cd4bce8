"""The PSO operators and loop of tuner.pso, on cheap analytic objectives (no rollouts)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tuner.pso import (
    PSOOptions,
    damp_inertia,
    initialise,
    move,
    new_velocity,
    optimise,
    paper_bounds,
    record_costs,
)


def sphere(target):
    def objective(x):
        return np.sum(((x - target) / (np.array(PSOOptions().upper) - PSOOptions().lower)) ** 2, axis=1)
    return objective


def test_defaults_are_the_papers_settings():
    options = PSOOptions()
    assert (options.population, options.iterations, options.dimensions) == (72, 20, 14)
    assert options.chi == pytest.approx(0.7298, abs=1e-4)
    assert options.c1 == pytest.approx(0.7298 * 2.05, abs=1e-3) and options.c1 == options.c2
    lower, upper = paper_bounds()
    assert lower[:8].tolist() == [0.001] * 8 and upper[:8].tolist() == [0.01] * 8
    assert lower[8:].tolist() == [50.0] * 6 and upper[8:].tolist() == [150.0] * 6
    assert np.allclose(options.velocity_limit, 0.1 * (upper - lower))


@pytest.mark.parametrize("kwargs, match", [
    ({"population": 1}, "population"),
    ({"population": True}, "integer"),
    ({"iterations": 0}, "iterations"),
    ({"phi1": 1.0, "phi2": 2.0}, "phi1 \\+ phi2 > 4"),
    ({"inertia_damping": 1.5}, "inertia_damping"),
    ({"velocity_fraction": 0.0}, "velocity_fraction"),
    ({"lower": (1.0, 2.0), "upper": (2.0, 1.0)}, "bound 1 is empty or inverted"),
    ({"lower": (1.0,), "upper": (1.0,)}, "bound 0 is empty"),
    ({"lower": (0.0, 0.0), "upper": (1.0,)}, "equal-length"),
    ({"lower": (0.0,), "upper": (math.inf,)}, "finite"),
])
def test_bad_options_are_rejected(kwargs, match):
    with pytest.raises((ValueError, TypeError), match=match):
        PSOOptions(**kwargs)


def test_initial_swarm_fills_the_box_and_is_seeded():
    options = PSOOptions()
    swarm = initialise(options, np.random.default_rng(3))
    assert swarm.position.shape == (72, 14)
    assert np.all(swarm.position >= options.lower) and np.all(swarm.position <= options.upper)
    assert np.all(swarm.velocity == 0) and np.all(np.isinf(swarm.best_cost))
    assert swarm.inertia == options.chi
    again = initialise(options, np.random.default_rng(3))
    assert np.array_equal(swarm.position, again.position)
    assert not np.array_equal(swarm.position, initialise(options, np.random.default_rng(4)).position)


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), spread=st.floats(0.1, 50.0))
def test_move_stays_in_the_box_and_mirrors_clipped_velocities(seed, spread):
    options = PSOOptions(population=8)
    rng = np.random.default_rng(seed)
    swarm = initialise(options, rng)
    velocity = spread * options.velocity_limit * rng.standard_normal(swarm.position.shape)
    moved = move(swarm, velocity, options)
    assert np.all(moved.position >= options.lower) and np.all(moved.position <= options.upper)
    raw = swarm.position + velocity
    clipped = (raw < options.lower) | (raw > options.upper)
    assert np.array_equal(moved.velocity[clipped], -velocity[clipped])
    assert np.array_equal(moved.velocity[~clipped], velocity[~clipped])
    assert np.array_equal(moved.position[~clipped], raw[~clipped])


def test_velocity_is_limited_and_bests_only_improve():
    options = PSOOptions(population=16)
    rng = np.random.default_rng(0)
    objective = sphere(np.array(options.lower))
    swarm = initialise(options, rng)
    swarm = record_costs(swarm, objective(swarm.position))
    for _ in range(5):
        velocity = new_velocity(swarm, options, rng)
        assert np.all(np.abs(velocity) <= options.velocity_limit)
        before = swarm.best_cost
        swarm = move(swarm, velocity, options)
        swarm = record_costs(swarm, objective(swarm.position))
        assert np.all(swarm.best_cost <= before)
        assert np.allclose(objective(swarm.best_position), swarm.best_cost)


def test_record_costs_rejects_what_the_objective_must_not_return():
    swarm = initialise(PSOOptions(population=4), np.random.default_rng(0))
    with pytest.raises(ValueError, match="NaN or -inf"):
        record_costs(swarm, [1.0, np.nan, 2.0, 3.0])
    with pytest.raises(ValueError, match="NaN or -inf"):
        record_costs(swarm, [1.0, -np.inf, 2.0, 3.0])
    with pytest.raises(ValueError, match="shape"):
        record_costs(swarm, [1.0, 2.0])


def test_an_infinite_cost_never_becomes_a_best():
    """+inf: a particle the objective rules out (diverged on a scenario)."""
    swarm = initialise(PSOOptions(population=3), np.random.default_rng(0))
    swarm = record_costs(swarm, [np.inf, 2.0, np.inf])
    assert swarm.best_cost.tolist() == [np.inf, 2.0, np.inf]
    assert swarm.global_best_index == 1
    moved = move(swarm, np.full_like(swarm.position, 1e-4), PSOOptions(population=3))
    again = record_costs(moved, [1.0, np.inf, np.inf])
    assert again.best_cost.tolist() == [1.0, 2.0, np.inf]
    assert np.array_equal(again.best_position[1], swarm.position[1])


def test_inertia_is_damped_per_generation():
    options = PSOOptions(population=4, iterations=4)
    result = optimise(sphere(np.array(options.lower)), options, np.random.default_rng(0))
    inertia = [g.inertia for g in result.history]
    assert inertia[0] == inertia[1] == pytest.approx(options.chi)
    assert inertia[2] == pytest.approx(options.chi * 0.9)
    assert inertia[3] == pytest.approx(options.chi * 0.81)
    assert damp_inertia(result.swarm, options).inertia == pytest.approx(options.chi * 0.9**4)


def test_optimise_finds_the_minimum_of_a_sphere():
    options = PSOOptions(population=24, iterations=40, inertia_damping=0.99)
    lower, upper = np.array(options.lower), np.array(options.upper)
    target = lower + 0.3 * (upper - lower)
    calls = []

    def objective(x):
        calls.append(x.shape)
        return sphere(target)(x)

    result = optimise(objective, options, np.random.default_rng(1))
    assert calls == [(24, 14)] * 40
    assert result.evaluations == 24 * 40
    best = [g.best_cost for g in result.history]
    assert all(b >= a for a, b in zip(best[1:], best[:-1], strict=True))
    assert result.best_cost < 1e-3 * result.initial_best_cost
    assert np.allclose(result.best_position, target, rtol=0, atol=0.02 * (upper - lower))


def test_same_seed_same_result_and_the_callback_sees_every_generation():
    options = PSOOptions(population=10, iterations=6)
    objective = sphere(np.array(options.upper))
    seen = []
    first = optimise(objective, options, np.random.default_rng(42), seen.append)
    second = optimise(objective, options, np.random.default_rng(42))
    other = optimise(objective, options, np.random.default_rng(43))
    assert [g.index for g in seen] == [1, 2, 3, 4, 5, 6]
    assert np.array_equal(first.best_position, second.best_position)
    assert [g.best_cost for g in first.history] == [g.best_cost for g in second.history]
    assert not np.array_equal(first.best_position, other.best_position)
