"""The adaptive impedance controller (Eqs. 8–12, 21, 24, 27) sample by sample."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from prosthesis_core import model
from prosthesis_core.closed_loop import ClosedLoopSettings, simulate
from prosthesis_core.controller import (
    MONITOR_SLICES,
    PAPER_GAINS,
    AdaptiveImpedanceController,
    ControllerConfig,
    ControllerGains,
)
from prosthesis_core.impedance import ImpedanceModel
from prosthesis_core.params import LegParams

GRAVITY = 9.81
L2, L3 = 0.425, 0.527


def independent_terms(q, dq, v, dv, p):
    """M v̇ + C v + g + R written from docs/equations.md in terms of p (no core kernels)."""
    c2, s2, c3, s3 = math.cos(q[1]), math.sin(q[1]), math.cos(q[2]), math.sin(q[2])
    c23, s23 = math.cos(q[1] + q[2]), math.sin(q[1] + q[2])
    m = np.array([[p[0], p[1] * c2 + p[2] * c23, p[2] * c23],
                  [p[1] * c2 + p[2] * c23, p[3] + 2 * p[4] * c3, p[5] + p[4] * c3],
                  [p[2] * c23, p[5] + p[4] * c3, p[5]]])
    c = np.zeros((3, 3))
    c[0, 1] = -p[1] * dq[1] * s2 - p[2] * (dq[1] + dq[2]) * s23
    c[0, 2] = -p[2] * (dq[1] + dq[2]) * s23
    c[1, 1] = -p[4] * dq[2] * s3
    c[1, 2] = -p[4] * (dq[1] + dq[2]) * s3
    c[2, 1] = p[4] * dq[1] * s3
    g = np.array([-p[0] * GRAVITY, -(p[1] * c2 + p[2] * c23) * GRAVITY, -p[2] * c23 * GRAVITY])
    r = np.array([p[7] * np.sign(dq[0]), p[6] * dq[1], 0.0])
    return m @ dv + c @ v + g + r


def independent_te(q, fx, fz):
    s2, c2 = math.sin(q[1]), math.cos(q[1])
    s23, c23 = math.sin(q[1] + q[2]), math.cos(q[1] + q[2])
    return np.array([fz, fz * (L2 * c2 + L3 * c23) - fx * (L2 * s2 + L3 * s23),
                     fz * L3 * c23 - fx * L3 * s23])


def independent_u(ctrl: AdaptiveImpedanceController, q, dq, grf, qd, dqd, ddqd):
    """Eq. 21 at one sample from the controller's state before the step."""
    gains, imp = ctrl.config.gains, ctrl.config.impedance
    lam, kd, phi = np.array(gains.lam), np.array(gains.Kd), np.array(gains.phi)
    eps, deps = ctrl.deviation[:3].copy(), ctrl.deviation[3:].copy()
    te = independent_te(q, *grf)
    ddeps = -(np.array(imp.damping) * deps + np.array(imp.stiffness) * eps + te) / np.array(imp.mass)
    qr, dqr, ddqr = qd + eps, dqd + deps, ddqd + ddeps
    e, de = q - qr, dq - dqr
    s = de + lam * e
    v, dv = dqr - lam * e, ddqr - lam * de
    u = independent_terms(q, dq, v, dv, ctrl.p_hat) + te - kd * np.clip(s / phi, -1, 1)
    return u, s, v, dv, qr, dqr


def random_sample(rng, far_from_reference=True):
    qd = np.array([0.01, 1.3, 0.4]) + rng.normal(0, 0.01, 3)
    dqd, ddqd = rng.normal(0, 0.5, 3), rng.normal(0, 5, 3)
    spread = 0.05 if far_from_reference else 1e-4
    q = qd + rng.normal(0, spread, 3)
    dq = dqd + rng.normal(0, 10 * spread, 3)
    grf = np.array([0.2 * 400.0, 400.0]) * rng.uniform(0, 1)
    return q, dq, grf, qd, dqd, ddqd


def test_effort_matches_an_independent_evaluation_of_eq21():
    rng = np.random.default_rng(21)
    ctrl = AdaptiveImpedanceController(ControllerConfig())
    checked_outside = 0
    for k in range(40):
        sample = random_sample(rng)
        expected, s, *_ = independent_u(ctrl, *sample)
        u = ctrl.step(*sample)
        np.testing.assert_allclose(u, expected, rtol=1e-10, atol=1e-8)
        np.testing.assert_allclose(ctrl.monitor[MONITOR_SLICES["s"]], s, rtol=1e-10, atol=1e-12)
        checked_outside += np.any(np.abs(s) > 0.5)
        assert ctrl.steps == k + 1
    # the check covered the reference model away from rest and adaptation in progress
    assert np.any(ctrl.deviation != 0)
    assert checked_outside > 10
    assert not np.array_equal(ctrl.p_hat, ControllerConfig().initial_parameter_estimate())


def test_no_adaptation_inside_the_boundary_layer():
    """|s| ≤ φ on every joint: s∆ = 0 and p̂ does not move (Eq. 24)."""
    rng = np.random.default_rng(24)
    ctrl = AdaptiveImpedanceController(ControllerConfig())
    p0 = ctrl.p_hat.copy()
    for _ in range(200):
        q, dq, grf, qd, dqd, ddqd = random_sample(rng, far_from_reference=False)
        # keep |s| ≤ φ: track the reference model's own qr, q̇r closely
        q = qd + ctrl.deviation[:3] + rng.normal(0, 1e-4, 3)
        dq = dqd + ctrl.deviation[3:] + rng.normal(0, 0.1, 3)
        ctrl.step(q, dq, grf, qd, dqd, ddqd)
        s = ctrl.monitor[MONITOR_SLICES["s"]]
        assert np.all(np.abs(s) <= 0.5)
        np.testing.assert_array_equal(ctrl.monitor[MONITOR_SLICES["s_delta"]], 0.0)
    np.testing.assert_array_equal(ctrl.p_hat, p0)


def test_adaptation_outside_the_layer_follows_eq27():
    """p̂ₖ₊₁ = p̂ₖ − h μ⁻¹ Yᵀ s∆ with s∆ = s − φ sat(s/φ)."""
    rng = np.random.default_rng(27)
    gains = ControllerGains(Kd=(80.0, 90.0, 100.0), lam=(100.0, 110.0, 120.0),
                            mu=(0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.07, 0.08), phi=(0.5, 0.4, 0.3))
    ctrl = AdaptiveImpedanceController(ControllerConfig(gains=gains, rate_hz=500.0))
    mu, phi = np.array(gains.mu), np.array(gains.phi)
    for _ in range(30):
        sample = random_sample(rng)
        p_before = ctrl.p_hat.copy()
        _, s, v, dv, _, _ = independent_u(ctrl, *sample)
        ctrl.step(*sample)
        s_delta = np.where(np.abs(s) <= phi, 0.0, s - phi * np.clip(s / phi, -1, 1))
        np.testing.assert_allclose(ctrl.monitor[MONITOR_SLICES["s_delta"]], s_delta, atol=1e-12)
        y = np.empty((3, 8))
        model.regressor(sample[0], sample[1], v, dv, GRAVITY, y)
        expected = p_before - (1.0 / 500.0) * (y.T @ s_delta) / mu
        np.testing.assert_allclose(ctrl.p_hat, expected, rtol=1e-10, atol=1e-12)
        np.testing.assert_array_equal(ctrl.monitor[MONITOR_SLICES["p_hat"]], p_before)
        assert np.all(np.sign(s_delta[s_delta != 0]) == np.sign(s[s_delta != 0]))


def far_outside_the_layer(ctrl, rng, samples):
    """Steps with q̇ far from q̇r (|s| ≫ φ): the transient a stall leaves, p̂'s largest moves."""
    for _ in range(samples):
        q, dq, grf, qd, dqd, ddqd = random_sample(rng)
        ctrl.step(q, dqd + ctrl.deviation[3:] + rng.normal(0, 20.0, 3), grf, qd, dqd, ddqd)


def test_an_adaptation_bound_keeps_p_hat_in_its_box_and_is_the_paper_law_inside_it():
    gains = ControllerGains(Kd=PAPER_GAINS.Kd, lam=PAPER_GAINS.lam, mu=(0.001,) * 8, adaptation_bound=0.3)
    bounded_ctrl = AdaptiveImpedanceController(ControllerConfig(gains=gains))
    free = AdaptiveImpedanceController(ControllerConfig(gains=replace(gains, adaptation_bound=0.0)))
    p0 = bounded_ctrl.p_hat.copy()
    low, high = bounded_ctrl.config.parameter_box()
    np.testing.assert_allclose(low, 0.7 * p0)
    np.testing.assert_allclose(high, 1.3 * p0)
    # Unbounded, the same transient drives entries of p̂ out of any leg's range (to 0 or below).
    far_outside_the_layer(free, np.random.default_rng(5), 50)
    assert np.any(free.p_hat <= 0.0)
    far_outside_the_layer(bounded_ctrl, np.random.default_rng(5), 50)
    assert np.all(bounded_ctrl.p_hat >= low) and np.all(bounded_ctrl.p_hat <= high)
    at_edge = (bounded_ctrl.p_hat == low) | (bounded_ctrl.p_hat == high)
    assert at_edge.any()
    # Inside the box the step is Eq. 27's, bit for bit: a slow adaptation's small move.
    slow = replace(gains, mu=(10.0,) * 8)
    bounded_ctrl = AdaptiveImpedanceController(ControllerConfig(gains=slow))
    free = AdaptiveImpedanceController(ControllerConfig(gains=replace(slow, adaptation_bound=0.0)))
    for ctrl in (bounded_ctrl, free):
        _, _, grf, qd, dqd, ddqd = random_sample(np.random.default_rng(9))
        for _ in range(5):  # |s| ≈ 0.6 > φ: adapting, slowly
            ctrl.step(qd + ctrl.deviation[:3], dqd + ctrl.deviation[3:] + 0.6, grf, qd, dqd, ddqd)
    assert np.any(bounded_ctrl.p_hat != p0)
    assert np.all(bounded_ctrl.p_hat > low) and np.all(bounded_ctrl.p_hat < high)
    np.testing.assert_array_equal(bounded_ctrl.p_hat, free.p_hat)


def test_the_offline_loop_bounds_p_hat_as_the_controller_does():
    """A trial whose p̂ is driven out of its box (a heavier leg, a fast adaptation) is the
    stateful controller's, sample by sample, with the same bound in both (what the lockstep
    bag's equality with tuner evaluate rests on)."""
    gains = ControllerGains(Kd=PAPER_GAINS.Kd, lam=PAPER_GAINS.lam, mu=(1e-3,) * 8, adaptation_bound=0.2)
    settings = ClosedLoopSettings(duration_s=1.0, scale=1.3)
    trial = simulate(gains, settings)
    free = simulate(replace(gains, adaptation_bound=0.0), settings)
    p0 = ControllerConfig(gains=gains).initial_parameter_estimate()
    assert np.any(np.abs(free.p_hat / p0 - 1) > 0.2)  # unbounded, it leaves the box
    assert np.all(np.abs(trial.p_hat / p0 - 1) <= 0.2 + 1e-12)
    ctrl = AdaptiveImpedanceController(ControllerConfig(gains=gains))
    for k in range(len(trial.t)):
        x, r = trial.x[k], trial.reference[k]
        u = ctrl.step(x[:3], x[3:], trial.grf[k], r[:3], r[3:6], r[6:9])
        np.testing.assert_array_equal(ctrl.monitor[MONITOR_SLICES["p_hat"]], trial.p_hat[k])
        np.testing.assert_array_equal(u, trial.u[k])


def test_one_joint_outside_adapts_only_through_that_joints_row():
    ctrl = AdaptiveImpedanceController(ControllerConfig())
    qd, dqd, ddqd = np.array([0.0, 1.3, 0.4]), np.zeros(3), np.zeros(3)
    q, dq = qd.copy(), dqd + np.array([0.0, 0.0, 2.0])  # s = (0, 0, 2): only the knee
    p0 = ctrl.p_hat.copy()
    ctrl.step(q, dq, np.zeros(2), qd, dqd, ddqd)
    np.testing.assert_allclose(ctrl.monitor[MONITOR_SLICES["s_delta"]], [0.0, 0.0, 1.5])
    moved = ctrl.p_hat != p0
    # knee row of Y has entries in columns 3, 5, 6 only (p3, p5, p6)
    assert set(np.nonzero(moved)[0]) <= {2, 4, 5}
    assert moved[2]  # a c23 ≠ 0 with gravity


def test_reference_model_tracks_qd_exactly_without_grf():
    """Te = 0: ε stays 0, so qr = qd and q̇r = q̇d exactly at every sample."""
    rng = np.random.default_rng(8)
    ctrl = AdaptiveImpedanceController(ControllerConfig())
    for _ in range(300):
        q, dq, _, qd, dqd, ddqd = random_sample(rng)
        ctrl.step(q, dq, np.zeros(2), qd, dqd, ddqd)
        np.testing.assert_array_equal(ctrl.monitor[MONITOR_SLICES["qr"]], qd)
        np.testing.assert_array_equal(ctrl.monitor[MONITOR_SLICES["dqr"]], dqd)
    np.testing.assert_array_equal(ctrl.deviation, 0.0)


def test_reference_model_yields_under_a_constant_grf():
    """Constant load: ε settles at −Kr⁻¹ Te (the impedance the paper asks for)."""
    ctrl = AdaptiveImpedanceController(ControllerConfig())
    q = np.array([0.0, 1.3, 0.4])
    grf = np.array([80.0, 400.0])
    for _ in range(3000):
        ctrl.step(q, np.zeros(3), grf, q, np.zeros(3), np.zeros(3))
    te = independent_te(q, *grf)
    np.testing.assert_allclose(ctrl.deviation[:3], -te / np.array(ImpedanceModel().stiffness), rtol=1e-6)
    np.testing.assert_allclose(ctrl.deviation[3:], 0.0, atol=1e-9)


def test_reset_restores_the_initial_state():
    ctrl = AdaptiveImpedanceController(ControllerConfig())
    rng = np.random.default_rng(3)
    for _ in range(20):
        ctrl.step(*random_sample(rng))
    ctrl.reset()
    assert ctrl.steps == 0
    np.testing.assert_array_equal(ctrl.deviation, 0.0)
    np.testing.assert_array_equal(ctrl.p_hat, ControllerConfig().initial_parameter_estimate())


def test_controller_knows_the_nominal_model_not_the_plant():
    nominal = ControllerConfig().initial_parameter_estimate()
    p = np.empty(8)
    model.parameter_vector(LegParams().as_array(), p)
    np.testing.assert_array_equal(nominal, p)
    np.testing.assert_array_equal(ControllerConfig().geometry(), [L2, L3, GRAVITY])


def test_paper_gains_and_vector_order():
    assert PAPER_GAINS.Kd == (89.0, 117.0, 103.0)
    assert PAPER_GAINS.lam == (105.0, 121.0, 98.0)
    assert PAPER_GAINS.phi == (0.5, 0.5, 0.5)
    vec = PAPER_GAINS.as_vector()
    np.testing.assert_array_equal(vec[:8], PAPER_GAINS.mu)
    np.testing.assert_array_equal(vec[8:11], PAPER_GAINS.Kd)
    np.testing.assert_array_equal(vec[11:], PAPER_GAINS.lam)
    assert ControllerGains.from_vector(vec) == PAPER_GAINS


@pytest.mark.parametrize(("kwargs", "name"), [
    (dict(Kd=(89.0, -1.0, 103.0)), "Kd"),
    (dict(lam=(105.0, 121.0)), "lambda"),
    (dict(mu=(0.01,) * 7 + (math.nan,)), "mu"),
    (dict(phi=(0.5, 0.0, 0.5)), "phi"),
    (dict(adaptation_bound=1.0), "adaptation_bound"),
    (dict(adaptation_bound=-0.1), "adaptation_bound"),
    (dict(adaptation_bound=math.nan), "adaptation_bound"),
    (dict(adaptation_bound="0.5"), "adaptation_bound"),
])
def test_gains_reject_bad_values(kwargs, name):
    values = dict(Kd=PAPER_GAINS.Kd, lam=PAPER_GAINS.lam, mu=PAPER_GAINS.mu) | kwargs
    with pytest.raises(ValueError, match=name):
        ControllerGains(**values)
    with pytest.raises(ValueError, match="14"):
        ControllerGains.from_vector(np.ones(13))


@pytest.mark.parametrize("rate", [0.0, -1.0, math.inf])
def test_controller_config_rejects_bad_rate(rate):
    with pytest.raises(ValueError, match="rate_hz"):
        ControllerConfig(rate_hz=rate)


def integrate_eq8(gait, te_samples, rate_hz, substeps, hold_reference):
    """qr at each sample from a fine RK4 of Eq. 8 itself, Mr(q̈r − q̈d) + Br(q̇r − q̇d) + Kr(qr − qd) = −Te,
    with T̂e held over each period. ``hold_reference`` freezes qd, q̇d, q̈d at the sample (a staircase)."""
    imp = ImpedanceModel()
    m, b, k = (np.array(v) for v in (imp.mass, imp.damping, imp.stiffness))
    period = 1.0 / rate_hz
    h = period / substeps
    x = gait.sample(0.0)[:6].copy()  # qr(0) = qd(0), q̇r(0) = q̇d(0)
    out = []
    for n, te in enumerate(te_samples):
        out.append(x[:3].copy())
        t0 = n * period
        held = gait.sample(t0)

        def f(t, state, te=te, held=held):
            ref = held if hold_reference else gait.sample(t)
            ddqr = ref[6:9] - (b * (state[3:] - ref[3:6]) + k * (state[:3] - ref[:3]) + te) / m
            return np.concatenate([state[3:], ddqr])

        for i in range(substeps):
            t = t0 + i * h
            k1 = f(t, x)
            k2 = f(t + h / 2, x + h / 2 * k1)
            k3 = f(t + h / 2, x + h / 2 * k2)
            k4 = f(t + h, x + h * k3)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return np.array(out)


def test_reference_model_follows_the_moving_gait_within_each_period(csu_gait):
    """qr from the controller equals a fine integration of Eq. 8 with qd(t) moving inside
    each period; a staircase (qd held over the period) would be off by far more."""
    rate, n = 1000.0, 120
    ctrl = AdaptiveImpedanceController(ControllerConfig(rate_hz=rate))
    q = np.array([0.0, 1.3, 0.4])
    grfs = [np.array([0.2, 1.0]) * 300.0 * (1 + math.sin(k / 15)) for k in range(n)]
    te_samples = [independent_te(q, *g) for g in grfs]
    qr = []
    for k, grf in enumerate(grfs):
        r = csu_gait.sample(k / rate)
        ctrl.step(q, np.zeros(3), grf, r[:3], r[3:6], r[6:9])
        qr.append(ctrl.monitor[MONITOR_SLICES["qr"]].copy())
    exact = integrate_eq8(csu_gait, te_samples, rate, 40, hold_reference=False)
    staircase = integrate_eq8(csu_gait, te_samples, rate, 40, hold_reference=True)
    error = np.max(np.abs(np.array(qr) - exact), axis=0)
    staircase_error = np.max(np.abs(staircase - exact), axis=0)
    assert np.all(error < 1e-8), error
    assert np.all(staircase_error > 100 * error + 1e-6), (error, staircase_error)
