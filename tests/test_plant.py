"""The plant (Eq. 1) and its fixed-step RK4 simulator with a zero-order-hold effort."""

from __future__ import annotations

import math

import numpy as np
import pytest

from prosthesis_core import model
from prosthesis_core.params import LegParams, TreadmillParams
from prosthesis_core.plant import (
    PlantConfig,
    PlantSimulator,
    leg_dynamics,
    plant_step,
    plant_workspace,
    sample_time,
)

RNG_SEED = 1015
FAR_BELT = TreadmillParams(s_z=100.0)  # the sole never reaches it: no contact
X_SWING = np.array([0.0, 1.2, 0.3, 0.0, 3.0, -4.0])


def p_of(leg: LegParams) -> np.ndarray:
    p = np.empty(model.N_PARAMS)
    model.parameter_vector(leg.as_array(), p)
    return p


def mechanical_energy(x, leg: LegParams, treadmill: TreadmillParams | None = None) -> float:
    """½ q̇ᵀ M q̇ + V(q) (+ the belt spring's ½ k_b depth² when a treadmill is given)."""
    p = p_of(leg)
    m = np.empty((3, 3))
    model.mass_matrix(x[:3], p, m)
    energy = 0.5 * x[3:] @ m @ x[3:] + model.potential_energy(x[:3], p, leg.g)
    if treadmill is not None:
        depth = model.foot_depth(x[:3], leg.l2, leg.l3) - treadmill.s_z
        energy += 0.5 * treadmill.k_b * max(depth, 0.0) ** 2
    return float(energy)


def kinetic_energy(x, leg: LegParams) -> float:
    m = np.empty((3, 3))
    model.mass_matrix(x[:3], p_of(leg), m)
    return float(0.5 * x[3:] @ m @ x[3:])


def run(leg, treadmill, x0, effort, steps, rate_hz=1000.0, substeps=4):
    sim = PlantSimulator(leg, treadmill, PlantConfig(rate_hz, substeps), np.asarray(x0, dtype=float))
    for _ in range(steps):
        sim.step(np.asarray(effort, dtype=float))
    return sim


# --- Eq. 1 assembled correctly ---------------------------------------------------

def test_leg_dynamics_satisfies_eq1():
    """M q̈ + C q̇ + g + R = u − Te, with Te = Jᵀ[Fx, Fz] from the foot kinematics."""
    rng = np.random.default_rng(RNG_SEED)
    leg, treadmill = LegParams().scaled(0.8), TreadmillParams()
    in_contact = 0
    for _ in range(50):
        x = np.concatenate([rng.uniform([-0.05, 1.0, 0.0], [0.05, 1.9, 1.2]), rng.uniform(-3, 3, 3)])
        u = rng.uniform(-300, 300, 3)
        xdot = leg_dynamics(0.0, x, u, leg, treadmill)
        np.testing.assert_array_equal(xdot[:3], x[3:])
        m, c, g, r = model.matrices(x[:3], x[3:], leg.as_array())
        q1, q2, q3 = x[:3]
        depth = q1 + leg.l2 * math.sin(q2) + leg.l3 * math.sin(q2 + q3) - treadmill.s_z
        fz = treadmill.k_b * max(depth, 0.0)
        in_contact += fz > 0
        s2, s23 = math.sin(q2), math.sin(q2 + q3)
        c2, c23 = math.cos(q2), math.cos(q2 + q3)
        jac = np.array([[0.0, -leg.l2 * s2 - leg.l3 * s23, -leg.l3 * s23],
                        [1.0, leg.l2 * c2 + leg.l3 * c23, leg.l3 * c23]])
        te = jac.T @ np.array([treadmill.beta * fz, fz])
        lhs = m @ xdot[3:] + c @ x[3:] + g + r
        np.testing.assert_allclose(lhs, u - te, rtol=1e-10, atol=1e-9)
    assert in_contact > 5


# --- energy ----------------------------------------------------------------------

ENERGY_TOLERANCE = 1e-8  # of the largest kinetic energy reached, RK4 at h = 0.1 ms


def test_energy_conserved_without_friction_damping_and_contact():
    """f = b = 0, belt 100 m below, u = 0: the leg swings and falls; E must stay put.

    Stated tolerance: |E(t) − E(0)| ≤ 1e-8 × max KE over 2 s at h = 0.1 ms
    (measured ~1e-14 relative; a wrong Coriolis or gravity term drifts by >1e-3).
    """
    leg = LegParams(f=0.0, b=0.0)
    sim = PlantSimulator(leg, FAR_BELT, PlantConfig(1000.0, 10), X_SWING)
    e0 = mechanical_energy(sim.state, leg)
    drift, ke_max = 0.0, kinetic_energy(sim.state, leg)
    for _ in range(2000):
        sim.step(np.zeros(3))
        drift = max(drift, abs(mechanical_energy(sim.state, leg) - e0))
        ke_max = max(ke_max, kinetic_energy(sim.state, leg))
        assert sim.grf[1] == 0.0
    assert ke_max > 100.0  # it really moved (the hip falls ~20 m in 2 s)
    assert drift <= ENERGY_TOLERANCE * ke_max


def test_energy_with_a_frictionless_belt_spring_is_conserved():
    """With β = 0 the belt is a conservative spring: E + ½ k_b depth² is constant.

    This pins the sign of Te in the plant. The contact kink costs RK4 accuracy, so the
    tolerance is 1e-5 of the largest kinetic energy over 0.5 s at h = 0.05 ms.
    """
    leg, belt = LegParams(f=0.0, b=0.0), TreadmillParams(beta=0.0)
    x0 = np.array([0.0, 1.3, 0.2, 0.2, 0.5, 0.0])
    sim = PlantSimulator(leg, belt, PlantConfig(1000.0, 20), x0)
    e0 = mechanical_energy(sim.state, leg, belt)
    drift, ke_max, fz_max = 0.0, 0.0, 0.0
    for _ in range(500):
        sim.step(np.zeros(3))
        drift = max(drift, abs(mechanical_energy(sim.state, leg, belt) - e0))
        ke_max = max(ke_max, kinetic_energy(sim.state, leg))
        fz_max = max(fz_max, sim.grf[1])
    assert fz_max > 500.0  # the foot hit the belt hard
    assert drift <= 1e-5 * ke_max


def test_damping_dissipates_exactly_b_dq2_squared():
    """b > 0, f = 0, no contact: E(0) − E(T) = ∫ b q̇2² dt (and E never rises)."""
    leg = LegParams(f=0.0, b=9.75)
    sim = PlantSimulator(leg, FAR_BELT, PlantConfig(10000.0, 1), X_SWING)
    e_prev = e0 = mechanical_energy(sim.state, leg)
    dissipated, h = 0.0, sim.config.period_s
    for _ in range(3000):
        w_before = sim.state[4]
        sim.step(np.zeros(3))
        dissipated += 0.5 * h * leg.b * (w_before**2 + sim.state[4] ** 2)  # trapezoid
        e = mechanical_energy(sim.state, leg)
        assert e <= e_prev + 1e-9
        e_prev = e
    assert dissipated > 5.0
    assert e0 - e_prev == pytest.approx(dissipated, rel=1e-4)


# --- zero-order hold and sub-steps -------------------------------------------------

def rk4_reference(x0, u, leg, treadmill, duration, steps):
    """An independent fine RK4 on the pure ẋ = f(t, x, u) with u held."""
    x, h = np.array(x0, dtype=float), duration / steps
    for k in range(steps):
        t = k * h
        k1 = leg_dynamics(t, x, u, leg, treadmill)
        k2 = leg_dynamics(t + h / 2, x + h / 2 * k1, u, leg, treadmill)
        k3 = leg_dynamics(t + h / 2, x + h / 2 * k2, u, leg, treadmill)
        k4 = leg_dynamics(t + h, x + h * k3, u, leg, treadmill)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def test_step_holds_the_effort_over_the_period():
    """One 1 kHz step with u = u_k equals a fine integration with u_k held for 1 ms."""
    leg = LegParams(f=0.0)
    u = np.array([-400.0, 30.0, -10.0])
    sim = PlantSimulator(leg, FAR_BELT, PlantConfig(1000.0, 4), X_SWING)
    sim.step(u)
    np.testing.assert_allclose(sim.state, rk4_reference(X_SWING, u, leg, FAR_BELT, 1e-3, 200),
                               rtol=1e-11, atol=1e-12)
    # Changing the effort in the next period does not touch the first one's result.
    first = sim.state.copy()
    sim.step(-u)
    np.testing.assert_allclose(sim.state, rk4_reference(first, -u, leg, FAR_BELT, 1e-3, 200),
                               rtol=1e-11, atol=1e-12)


def test_substeps_are_plain_rk4_steps():
    """n sub-steps of one period = n single-step periods at n times the rate."""
    leg, belt = LegParams(), TreadmillParams()
    u = np.array([200.0, 10.0, 5.0])
    x0 = np.array([0.01, 1.3, 0.25, 0.1, 1.0, -2.0])
    coarse = run(leg, belt, x0, u, steps=10, rate_hz=1000.0, substeps=8)
    fine = run(leg, belt, x0, u, steps=80, rate_hz=8000.0, substeps=1)
    np.testing.assert_allclose(coarse.state, fine.state, rtol=1e-12, atol=1e-12)


def test_substep_error_shrinks_like_h4():
    """Smooth case (no contact, no Coulomb friction): halving h cuts the error ~16×."""
    leg = LegParams(f=0.0)
    u = (300.0, 20.0, -5.0)
    ref = run(leg, FAR_BELT, X_SWING, u, steps=10, rate_hz=50.0, substeps=512).state
    errors = [np.max(np.abs(run(leg, FAR_BELT, X_SWING, u, 10, 50.0, n).state - ref))
              for n in (1, 2, 4, 8)]
    ratios = [a / b for a, b in zip(errors[:-1], errors[1:], strict=True)]
    assert all(11.0 < r < 25.0 for r in ratios), (errors, ratios)


@pytest.mark.parametrize(("friction", "pos_tol", "vel_tol"), [(0.0, 1e-5, 1e-5), (83.33, 2e-4, 1e-3)])
def test_4_and_64_substeps_agree_with_contact(friction, pos_tol, vel_tol):
    """The default 4 sub-steps at 1 kHz against 64, leg falling onto the belt for 0.2 s.

    Errors relative to 1 + |x|. Without hip friction only the contact kink costs order
    (measured 8e-7 / 1.4e-6); the Coulomb friction's sign switches inside periods cost
    more (measured 5e-5 / 1.8e-4).
    """
    leg, belt = LegParams(f=friction), TreadmillParams()
    x0 = np.array([0.0, 1.3, 0.2, 0.2, 0.5, 0.0])
    u = np.array([-300.0, 15.0, 5.0])
    sims = [PlantSimulator(leg, belt, PlantConfig(1000.0, n), x0) for n in (4, 64)]
    fz_max = 0.0
    for _ in range(200):
        for sim in sims:
            sim.step(u)
        fz_max = max(fz_max, sims[1].grf[1])
        a, b = sims[0].state, sims[1].state
        relative = np.abs(a - b) / (1.0 + np.abs(b))
        assert np.max(relative[:3]) < pos_tol and np.max(relative[3:]) < vel_tol
    assert fz_max > 500.0  # the comparison includes hard contact


def test_grf_reported_each_step_matches_the_state():
    leg, belt = LegParams(), TreadmillParams()
    sim = PlantSimulator(leg, belt, PlantConfig(1000.0, 4), np.array([0.0, 1.3, 0.2, 0.2, 0.5, 0.0]))
    contact = 0
    for k in range(300):
        sim.step(np.array([-200.0 * math.sin(k / 30), 10.0, 0.0]))
        q1, q2, q3 = sim.state[:3]
        depth = q1 + leg.l2 * math.sin(q2) + leg.l3 * math.sin(q2 + q3) - belt.s_z
        fz = belt.k_b * max(depth, 0.0)
        assert sim.grf[1] == pytest.approx(fz, rel=1e-12, abs=1e-12)
        assert sim.grf[0] == pytest.approx(belt.beta * fz, rel=1e-12, abs=1e-12)
        contact += fz > 0
    assert contact > 20
    assert sim.steps == 300
    assert sim.time_s == pytest.approx(0.3)
    assert sample_time(300, 1000.0) == sim.time_s


def test_plant_step_kernel_leaves_its_input_alone():
    leg = LegParams()
    p = p_of(leg)
    x = X_SWING.copy()
    out = np.empty(6)
    plant_step(x, np.zeros(3), p, leg.as_array(), TreadmillParams().as_array(), 1e-3, 4, out,
               plant_workspace())
    np.testing.assert_array_equal(x, X_SWING)
    assert not np.array_equal(out, x)


# --- validation -------------------------------------------------------------------

@pytest.mark.parametrize("x0", [
    np.zeros(5), np.zeros(7), np.zeros((2, 3)),
    np.array([0.0, 1.2, 0.3, np.nan, 0.0, 0.0]),
    np.array([0.0, np.inf, 0.3, 0.0, 0.0, 0.0]),
])
def test_reset_rejects_bad_initial_states(x0):
    sim = PlantSimulator(LegParams(), TreadmillParams(), PlantConfig(), X_SWING)
    with pytest.raises(ValueError, match="initial state"):
        sim.reset(x0)
    np.testing.assert_array_equal(sim.state, X_SWING)  # a rejected reset changes nothing
    with pytest.raises(ValueError, match="initial state"):
        PlantSimulator(LegParams(), TreadmillParams(), PlantConfig(), x0)


def test_reset_restarts_time_and_grf():
    sim = run(LegParams(), TreadmillParams(), X_SWING, np.zeros(3), steps=5)
    x_contact = np.array([0.05, math.pi / 2, 0.0, 0.0, 0.0, 0.0])  # sole 0.097 m into the belt
    sim.reset(x_contact)
    assert sim.steps == 0 and sim.time_s == 0.0
    assert sim.grf[1] == pytest.approx(37000.0 * (0.05 + 0.952 - 0.905))


@pytest.mark.parametrize("kwargs", [dict(rate_hz=0.0), dict(rate_hz=-1000.0), dict(rate_hz=math.nan),
                                    dict(substeps=0), dict(substeps=2.5)])
def test_plant_config_rejects_bad_values(kwargs):
    name = next(iter(kwargs))
    with pytest.raises(ValueError, match=name):
        PlantConfig(**kwargs)


@pytest.mark.parametrize("effort", [np.zeros(2), np.zeros(4), [0.0, math.nan, 0.0], [math.inf, 0.0, 0.0]])
def test_step_rejects_bad_efforts_and_keeps_the_state(effort):
    sim = PlantSimulator(LegParams(), TreadmillParams(), PlantConfig(), X_SWING)
    with pytest.raises(ValueError, match="effort"):
        sim.step(effort)
    np.testing.assert_array_equal(sim.state, X_SWING)
    assert sim.steps == 0
