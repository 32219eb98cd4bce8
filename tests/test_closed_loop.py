"""Offline sampled-data closed loop: the pinned 1 kHz finding, batch = single, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from prosthesis_core.closed_loop import ClosedLoopSettings, simulate, simulate_batch
from prosthesis_core.controller import (
    PAPER_GAINS,
    AdaptiveImpedanceController,
    ControllerConfig,
    ControllerGains,
)
from prosthesis_core.cost import TableII
from prosthesis_core.model import ground_reaction
from prosthesis_core.params import PAPER_X0, LegParams, TreadmillParams
from prosthesis_core.plant import PlantConfig, PlantSimulator

SHORT = 0.3  # s; enough for a heel strike and adaptation, cheap


# --- the sampled-data finding (docs/equations.md, "What the paper does not cover") -----------

def test_minus_30_percent_at_1khz_with_paper_gains_diverges(csu_gait):
    result = simulate(PAPER_GAINS, ClosedLoopSettings(scale=0.7, rate_hz=1000.0), csu_gait)
    assert result.diverged
    assert result.diverged_at is not None and 0.0 < result.diverged_at < 0.1
    assert result.summary()["diverged"] is True
    # the recorded samples stop at the divergence
    assert len(result.t) == round(result.diverged_at * 1000.0)
    # mechanism: the knee-inertia estimate p̂6 = m3 c3² + I3z runs away before the blow-up
    assert result.p_hat[-1, 5] > 3.0 * result.p_hat[0, 5]


def test_nominal_at_1khz_holds_for_the_whole_trial(csu_gait):
    result = simulate(PAPER_GAINS, ClosedLoopSettings(scale=1.0, rate_hz=1000.0, duration_s=4.0), csu_gait)
    assert not result.diverged and result.diverged_at is None
    assert len(result.t) == 4000 and result.table.samples == 4000
    assert np.all(np.isfinite(result.x)) and np.all(np.isfinite(result.u))
    # tracking in the paper's range: mm on the hip, hundredths of a radian on the joints
    assert result.table.rmse[0] < 0.005 and max(result.table.rmse[1:3]) < 0.03
    assert math.isfinite(result.table.cost)


def test_minus_30_percent_at_10khz_holds(csu_gait):
    result = simulate(PAPER_GAINS, ClosedLoopSettings(scale=0.7, rate_hz=10000.0, duration_s=4.0), csu_gait)
    assert not result.diverged
    assert len(result.t) == 40000
    assert result.table.rmse[0] < 0.01 and max(result.table.rmse[1:3]) < 0.03


# --- batch agrees with single ---------------------------------------------------------

def test_batch_agrees_with_single_runs(csu_gait):
    rng = np.random.default_rng(34)
    settings = ClosedLoopSettings(duration_s=SHORT)
    vectors = [PAPER_GAINS.as_vector()]
    for _ in range(4):
        vectors.append(np.concatenate([rng.uniform(0.005, 0.02, 8), rng.uniform(50, 150, 6)]))
    vectors.append(PAPER_GAINS.as_vector())
    scales = [1.0, 0.8, 1.0, 1.3, 0.9, 0.7]  # the last one diverges
    batch = simulate_batch(np.array(vectors), scales, settings, csu_gait)
    assert batch.cost.shape == (6,)
    assert batch.diverged[-1] and not batch.diverged[0]
    for i, (vector, scale) in enumerate(zip(vectors, scales, strict=True)):
        single = simulate(ControllerGains.from_vector(vector),
                          ClosedLoopSettings(duration_s=SHORT, scale=scale), csu_gait)
        assert batch.cost[i] == pytest.approx(single.table.cost, rel=1e-12)
        np.testing.assert_allclose(batch.tables[i].rmse, single.table.rmse, rtol=1e-12)
        np.testing.assert_allclose(batch.tables[i].rmsu, single.table.rmsu, rtol=1e-12)
        assert bool(batch.diverged[i]) == single.diverged
        if single.diverged:
            assert batch.diverged_at[i] == single.diverged_at
            assert batch.completed_fraction[i] == pytest.approx(single.diverged_at / SHORT)
        else:
            assert batch.completed_fraction[i] == 1.0


def test_batch_agrees_with_single_runs_with_scaled_geometry(csu_gait):
    """Each rollout's own leg (lengths too) sets its GRF, not the first rollout's."""
    settings = ClosedLoopSettings(duration_s=SHORT, scale_geometry=True)
    scales = [1.0, 0.97, 1.03]
    batch = simulate_batch(np.tile(PAPER_GAINS.as_vector(), (3, 1)), scales, settings, csu_gait)
    for i, scale in enumerate(scales):
        single = simulate(PAPER_GAINS, ClosedLoopSettings(duration_s=SHORT, scale=scale, scale_geometry=True),
                          csu_gait)
        assert batch.cost[i] == pytest.approx(single.table.cost, rel=1e-12)
    assert len(set(batch.cost)) == 3


def test_same_call_twice_gives_identical_arrays(csu_gait):
    settings = ClosedLoopSettings(duration_s=SHORT, scale=1.2)
    a, b = simulate(PAPER_GAINS, settings, csu_gait), simulate(PAPER_GAINS, settings, csu_gait)
    for name in ("t", "x", "reference", "u", "grf", "qr", "dqr", "s", "s_delta", "p_hat", "p_true"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.table == b.table


# --- the compiled loop is the plant and the controller, nothing else ---------------------

def test_closed_loop_equals_the_stateful_plant_and_controller(csu_gait):
    """Re-run 150 samples by hand with PlantSimulator and AdaptiveImpedanceController."""
    leg = LegParams().scaled(0.9)
    settings = ClosedLoopSettings(duration_s=0.15, scale=0.9)
    result = simulate(PAPER_GAINS, settings, csu_gait)
    plant = PlantSimulator(leg, TreadmillParams(), PlantConfig(1000.0, 4), csu_gait.sample(0.0)[:6])
    ctrl = AdaptiveImpedanceController(ControllerConfig())
    for k in range(150):
        r = csu_gait.sample(k / 1000.0)
        np.testing.assert_allclose(plant.state, result.x[k], rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(plant.grf, result.grf[k], rtol=1e-12, atol=1e-9)
        u = ctrl.step(plant.state[:3], plant.state[3:], plant.grf, r[:3], r[3:6], r[6:9])
        np.testing.assert_allclose(u, result.u[k], rtol=1e-10, atol=1e-9)
        plant.step(u)
    assert np.any(result.grf[:, 1] > 0)  # a heel strike happened in the window


@pytest.mark.parametrize("delay", [1, 2])
def test_command_delay_applies_each_command_delay_periods_late(csu_gait, delay):
    """By hand: a FIFO of the controller's commands, zeros until the first one is due."""
    settings = ClosedLoopSettings(duration_s=0.05, command_delay=delay)
    result = simulate(PAPER_GAINS, settings, csu_gait)
    plant = PlantSimulator(LegParams(), TreadmillParams(), PlantConfig(1000.0, 4), csu_gait.sample(0.0)[:6])
    ctrl = AdaptiveImpedanceController(ControllerConfig())
    in_flight = [np.zeros(3)] * delay
    n = len(result.u)  # the paper's gains leave within ~30 ms of late commands: up to there
    assert n >= 15
    for k in range(n):
        r = csu_gait.sample(k / 1000.0)
        np.testing.assert_allclose(plant.state, result.x[k], rtol=1e-12, atol=1e-13)
        in_flight.append(ctrl.step(plant.state[:3], plant.state[3:], plant.grf, r[:3], r[3:6], r[6:9]))
        applied = in_flight.pop(0)
        np.testing.assert_allclose(applied, result.u[k], rtol=1e-10, atol=1e-9)
        plant.step(applied)
    np.testing.assert_array_equal(result.u[:delay], 0.0)
    assert result.summary()["command_delay"] == delay


def test_papers_gains_do_not_survive_a_one_period_command_delay(csu_gait):
    late = simulate(PAPER_GAINS, ClosedLoopSettings(duration_s=SHORT, command_delay=1), csu_gait)
    assert late.diverged and late.diverged_at < 0.1
    assert not simulate(PAPER_GAINS, ClosedLoopSettings(duration_s=SHORT), csu_gait).diverged


def test_recorded_arrays_are_consistent(csu_gait):
    settings = ClosedLoopSettings(duration_s=SHORT)
    result = simulate(PAPER_GAINS, settings, csu_gait)
    np.testing.assert_array_equal(result.t, np.arange(300) / 1000.0)
    np.testing.assert_array_equal(result.x[0], csu_gait.sample(0.0)[:6])  # x0 = [qd(0), q̇d(0)]
    np.testing.assert_array_equal(result.reference, csu_gait.grid(300, 1000.0))
    leg, belt = LegParams().as_array(), TreadmillParams().as_array()
    for k in range(0, 300, 17):
        grf = np.empty(2)
        ground_reaction(result.x[k, :3], leg, belt, grf)
        np.testing.assert_array_equal(result.grf[k], grf)
    assert TableII.from_arrays(result.x, result.reference, result.u) == result.table
    np.testing.assert_array_equal(result.p_hat[0], ControllerConfig().initial_parameter_estimate())
    np.testing.assert_array_equal(result.qr[0], csu_gait.sample(0.0)[:3])  # qr(0) = qd(0)


def test_paper_initial_state_option(csu_gait):
    result = simulate(PAPER_GAINS, ClosedLoopSettings(duration_s=0.05, x0="paper"), csu_gait)
    np.testing.assert_array_equal(result.x[0], PAPER_X0)


def test_effort_bound_flags_divergence_at_the_first_violation(csu_gait):
    free = simulate(PAPER_GAINS, ClosedLoopSettings(duration_s=SHORT), csu_gait)
    bound = (1.0e4, 1.0e4, 0.5 * float(np.max(np.abs(free.u[:, 2]))))
    first = int(np.argmax(np.abs(free.u[:, 2]) > bound[2]))
    assert first > 10
    capped = simulate(PAPER_GAINS, ClosedLoopSettings(duration_s=SHORT, effort_bound=bound), csu_gait)
    assert capped.diverged and capped.diverged_at == pytest.approx(first / 1000.0)
    np.testing.assert_array_equal(capped.u, free.u[:first])


def test_non_finite_state_is_divergence_at_that_sample(csu_gait):
    """No effort or travel bound: the −30 % run blows up; diverged_at is the first sample
    whose state is non-finite (found here by stepping the plant and controller by hand)."""
    unbounded = dict(effort_bound=(math.inf,) * 3, hip_travel_bound_m=math.inf)
    result = simulate(PAPER_GAINS, ClosedLoopSettings(scale=0.7, duration_s=0.2, **unbounded), csu_gait)
    plant = PlantSimulator(LegParams().scaled(0.7), TreadmillParams(), PlantConfig(1000.0, 4),
                           csu_gait.sample(0.0)[:6])
    ctrl = AdaptiveImpedanceController(ControllerConfig())
    first_bad = None
    with np.errstate(all="ignore"):
        for k in range(200):
            r = csu_gait.sample(k / 1000.0)
            plant.step(ctrl.step(plant.state[:3], plant.state[3:], plant.grf, r[:3], r[3:6], r[6:9]))
            if not np.all(np.isfinite(plant.state)):
                first_bad = k + 1
                break
    assert first_bad is not None
    assert result.diverged and result.diverged_at == pytest.approx(first_bad / 1000.0)
    assert np.all(np.isfinite(result.x)) and len(result.x) == first_bad


def test_default_substeps_are_converged_in_the_loop(csu_gait):
    """4 vs 64 plant sub-steps per 1 kHz period: Cost within 1e-3 relative (measured 3e-4;
    the hip's Coulomb friction keeps RK4 from its full order)."""
    costs = [simulate(PAPER_GAINS, ClosedLoopSettings(duration_s=0.5, substeps=n), csu_gait).table.cost
             for n in (4, 64)]
    assert costs[0] == pytest.approx(costs[1], rel=1e-3)


@pytest.mark.parametrize(("kwargs", "word"), [
    (dict(rate_hz=0.0), "rate_hz"), (dict(duration_s=-1.0), "duration_s"),
    (dict(duration_s=math.nan), "duration_s"), (dict(scale=0.0), "scale"),
    (dict(x0="standing"), "x0"), (dict(substeps=0), "substeps"),
    (dict(duration_s=1e-5), "sample"), (dict(command_delay=-1), "command_delay"),
    (dict(command_delay=1.5), "command_delay"), (dict(command_delay=True), "command_delay"),
])
def test_settings_reject_bad_values(kwargs, word):
    with pytest.raises(ValueError, match=word):
        ClosedLoopSettings(**kwargs)


def test_batch_rejects_bad_gains(csu_gait):
    vector = PAPER_GAINS.as_vector()
    vector[9] = -1.0
    with pytest.raises(ValueError, match="gain"):
        simulate_batch(vector[None, :], [1.0], ClosedLoopSettings(duration_s=0.01), csu_gait)


@pytest.mark.parametrize(("vectors", "scales", "phi", "word"), [
    (PAPER_GAINS.as_vector()[None, :13], [1.0], (0.5, 0.5, 0.5), "14"),  # would read past the row
    (np.tile(PAPER_GAINS.as_vector(), (2, 1)), [1.0, 0.9, 0.8], (0.5, 0.5, 0.5), "scales"),
    (PAPER_GAINS.as_vector()[None, :], [1.0], (0.5, 0.5), "phi"),
    (PAPER_GAINS.as_vector()[None, :], [1.0], (0.5, 0.0, 0.5), "phi"),
])
def test_batch_rejects_bad_shapes(csu_gait, vectors, scales, phi, word):
    with pytest.raises(ValueError, match=word):
        simulate_batch(vectors, scales, ClosedLoopSettings(duration_s=0.01), csu_gait, phi=phi)


def test_batch_broadcasts_one_scale(csu_gait):
    vectors = np.tile(PAPER_GAINS.as_vector(), (3, 1))
    settings = ClosedLoopSettings(duration_s=0.05)
    one = simulate_batch(vectors, 1.1, settings, csu_gait)
    each = simulate_batch(vectors, [1.1, 1.1, 1.1], settings, csu_gait)
    np.testing.assert_array_equal(one.cost, each.cost)
    assert one.cost[0] == one.cost[2]
