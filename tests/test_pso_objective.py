"""tuner.objective: the batched Cost agrees with the single-rollout evaluate, and the
divergence penalty is finite, above every stable cost and graded by how early."""

from dataclasses import replace

import numpy as np
import pytest

from prosthesis_core.closed_loop import BatchResult, ClosedLoopSettings, simulate
from prosthesis_core.controller import PAPER_GAINS, ControllerGains
from prosthesis_core.cost import TableII
from tuner.objective import COST_CEILING, RolloutObjective, penalised_cost
from tuner.pso import PSOOptions, initialise

SHORT = ClosedLoopSettings(duration_s=0.6)


@pytest.fixture(scope="module")
def particles():
    swarm = initialise(PSOOptions(population=5), np.random.default_rng(7))
    return np.vstack([PAPER_GAINS.as_vector(), swarm.position])


def test_batched_cost_matches_single_evaluate(particles, csu_gait):
    scales = (0.7, 1.0, 1.3)
    objective = RolloutObjective(SHORT, csu_gait, scales)
    cost, diverged = objective.per_case(particles)
    assert cost.shape == diverged.shape == (len(particles), 3)
    assert objective.rollouts == 3 * len(particles)
    checked = 0
    for i, vector in enumerate(particles):
        for j, scale in enumerate(scales):
            single = simulate(ControllerGains.from_vector(vector),
                              ClosedLoopSettings(duration_s=SHORT.duration_s, scale=scale), csu_gait)
            assert diverged[i, j] == single.diverged
            if single.diverged:
                expected = COST_CEILING * (2.0 - single.diverged_at / SHORT.duration_s)
                assert cost[i, j] == pytest.approx(expected, rel=1e-12)
            else:
                assert cost[i, j] == pytest.approx(single.table.cost, rel=1e-6)
                checked += 1
    assert diverged[0, 0], "the paper's gains diverge at 0.7 and 1 kHz"
    assert checked >= 10


def test_worst_and_mean_aggregate_the_per_scale_costs(particles, csu_gait):
    worst = RolloutObjective(SHORT, csu_gait, (0.7, 1.0), "worst")
    mean = RolloutObjective(SHORT, csu_gait, (0.7, 1.0), "mean")
    per_scale, _ = worst.per_case(particles)
    assert np.array_equal(worst(particles), per_scale.max(axis=1))
    assert np.allclose(mean(particles), per_scale.mean(axis=1))
    assert np.all(np.isfinite(worst(particles)))


def test_a_particle_that_diverges_on_any_scale_ranks_below_stable_ones(particles, csu_gait):
    objective = RolloutObjective(SHORT, csu_gait, (0.7, 1.0, 1.3))
    costs, diverged = objective.per_case(particles)
    robust = objective(particles)
    unstable, stable = diverged.any(axis=1), ~diverged.any(axis=1)
    assert unstable.any() and stable.any()
    assert robust[unstable].min() > COST_CEILING >= robust[stable].max()


def _batch(costs, completed):
    tables = [TableII((0.1,) * 6, (1.0,) * 3, c, 0.0, c, 10) for c in costs]
    completed = np.asarray(completed, dtype=float)
    diverged_at = np.where(completed < 1.0, completed * 4.0, np.nan)
    return BatchResult(tables, diverged_at, completed)


def test_penalty_is_finite_above_the_ceiling_and_graded():
    cost = penalised_cost(_batch([3.0, 4.0, np.nan, 2.0, np.nan], [1.0, 0.9, 0.5, 0.0, 1.0]))
    assert np.all(np.isfinite(cost))
    assert cost[0] == 3.0
    assert COST_CEILING < cost[1] < cost[2] < cost[3] == 2 * COST_CEILING
    assert cost[4] == 2 * COST_CEILING  # a NaN cost without divergence is still penalised


def test_objective_rejects_bad_configuration(csu_gait):
    with pytest.raises(ValueError, match="scales"):
        RolloutObjective(SHORT, csu_gait, ())
    with pytest.raises(ValueError, match="scales"):
        RolloutObjective(SHORT, csu_gait, (0.7, -1.0))
    with pytest.raises(ValueError, match="aggregate"):
        RolloutObjective(SHORT, csu_gait, (1.0,), "median")


def test_command_delays_add_one_column_per_delay_and_scale(particles, csu_gait):
    both = RolloutObjective(SHORT, csu_gait, (0.7, 1.0), command_delays=(0, 1))
    assert both.cases == [(0.7, 0), (1.0, 0), (0.7, 1), (1.0, 1)]
    cost, diverged = both.per_case(particles)
    for delay, columns in ((0, slice(0, 2)), (1, slice(2, 4))):
        alone = RolloutObjective(replace(SHORT, command_delay=delay), csu_gait, (0.7, 1.0))
        alone_cost, alone_diverged = alone.per_case(particles)
        np.testing.assert_array_equal(cost[:, columns], alone_cost)
        np.testing.assert_array_equal(diverged[:, columns], alone_diverged)
    assert both.rollouts == len(particles) * 4
    np.testing.assert_array_equal(both(particles), cost.max(axis=1))


def test_command_delays_default_to_the_settings_delay(csu_gait):
    assert RolloutObjective(replace(SHORT, command_delay=2), csu_gait).command_delays == (2,)
    with pytest.raises(ValueError, match="command_delay"):
        RolloutObjective(SHORT, csu_gait, command_delays=(-1,))
