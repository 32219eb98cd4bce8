"""The leg model against its own physics (Eqs. 1–5, 13–15, Table I).

Independent derivations here (centre-of-mass kinematics, Christoffel symbols, the
foot-position Jacobian) are written from the geometry, not copied from the core, so
a wrong sign or a dropped term in the core fails them.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from prosthesis_core import model
from prosthesis_core.params import LEG_FIELDS, TREADMILL_FIELDS, LegParams, TreadmillParams

RNG_SEED = 20150101


def p_of(leg: LegParams) -> np.ndarray:
    p = np.empty(model.N_PARAMS)
    model.parameter_vector(leg.as_array(), p)
    return p


def core_terms(leg: LegParams, q, dq, v, dv):
    """M, C, g, R from the core kernels at one state, and Y."""
    p = p_of(leg)
    m, c = np.empty((3, 3)), np.empty((3, 3))
    g, r, y = np.empty(3), np.empty(3), np.empty((3, 8))
    model.mass_matrix(q, p, m)
    model.coriolis_matrix(q, dq, p, c)
    model.gravity_vector(q, p, leg.g, g)
    model.friction_vector(dq, p, r)
    model.regressor(q, dq, v, dv, leg.g, y)
    return p, m, c, g, r, y


def mass_matrix_of(q, p) -> np.ndarray:
    out = np.empty((3, 3))
    model.mass_matrix(np.asarray(q, dtype=np.float64), p, out)
    return out


# --- parameter dataclasses ---------------------------------------------------------

POSITIVE_LEG = ("m1", "m2", "m3", "l2", "l3", "c2", "c3", "I2z", "I3z", "g")


@pytest.mark.parametrize("name", POSITIVE_LEG)
@pytest.mark.parametrize("value", [0.0, -1.0])
def test_leg_params_reject_non_positive(name, value):
    with pytest.raises(ValueError, match=rf"LegParams\.{name}\b"):
        LegParams(**{name: value})


@pytest.mark.parametrize("name", ["f", "b"])
def test_leg_params_friction_may_be_zero_not_negative(name):
    assert getattr(LegParams(**{name: 0.0}), name) == 0.0
    with pytest.raises(ValueError, match=rf"LegParams\.{name}\b"):
        LegParams(**{name: -0.1})


@pytest.mark.parametrize("name", LEG_FIELDS)
@pytest.mark.parametrize("value", [math.nan, math.inf])
def test_leg_params_reject_non_finite(name, value):
    with pytest.raises(ValueError, match=rf"LegParams\.{name}\b"):
        LegParams(**{name: value})


@pytest.mark.parametrize("name", TREADMILL_FIELDS)
@pytest.mark.parametrize("value", [math.nan, -1.0])
def test_treadmill_params_reject_bad_values(name, value):
    with pytest.raises(ValueError, match=rf"TreadmillParams\.{name}\b"):
        TreadmillParams(**{name: value})


@pytest.mark.parametrize("name", ["s_z", "k_b"])
def test_treadmill_standoff_and_stiffness_must_be_positive(name):
    with pytest.raises(ValueError, match=rf"TreadmillParams\.{name}\b"):
        TreadmillParams(**{name: 0.0})


def test_params_reject_non_numbers():
    with pytest.raises(TypeError, match=r"LegParams\.m2"):
        LegParams(m2="heavy")
    with pytest.raises(TypeError, match=r"LegParams\.m1"):
        LegParams(m1=True)


def test_params_are_frozen():
    leg = LegParams()
    with pytest.raises(AttributeError):
        leg.m1 = 1.0  # type: ignore[misc]


def test_from_mapping_rejects_unknown_keys_and_names_them():
    with pytest.raises(ValueError, match="mass1"):
        LegParams.from_mapping({"m1": 40.0, "mass1": 3.0})
    with pytest.raises(ValueError, match="stiffness"):
        TreadmillParams.from_mapping({"stiffness": 1.0})


def test_from_mapping_validates_and_names_the_field():
    assert LegParams.from_mapping({"m1": "41.5"}).m1 == 41.5
    assert TreadmillParams.from_mapping({"k_b": 30000}).k_b == 30000.0
    with pytest.raises(ValueError, match=r"LegParams\.l3"):
        LegParams.from_mapping({"l3": -0.5})
    with pytest.raises(ValueError, match=r"\bm3\b"):
        LegParams.from_mapping({"m3": "heavy"})
    with pytest.raises(ValueError, match=r"\bbeta\b"):
        TreadmillParams.from_mapping({"beta": None})
    with pytest.raises(TypeError, match=r"LegParams\.m1"):
        LegParams.from_mapping({"m1": True})


def test_scaled_changes_only_the_uncertain_parameters():
    nominal = LegParams()
    plant = nominal.scaled(0.7)
    for name in ("m1", "m2", "m3", "c2", "c3", "I2z", "I3z", "f", "b"):
        assert getattr(plant, name) == pytest.approx(0.7 * getattr(nominal, name), rel=1e-15)
    for name in ("l2", "l3", "g"):
        assert getattr(plant, name) == getattr(nominal, name)
    geometric = nominal.scaled(1.3, geometry=True)
    assert geometric.l2 == pytest.approx(1.3 * nominal.l2)
    assert geometric.l3 == pytest.approx(1.3 * nominal.l3)
    with pytest.raises(ValueError, match="factor"):
        nominal.scaled(0.0)


def test_parameter_vector_eq14_at_table1():
    """p of Eq. 14 at Table I, computed here by hand from the formulas."""
    m1, m2, m3, l2, c2, c3, i2, i3 = 40.5969, 8.5731, 2.29, 0.425, 0.09, 0.32, 0.138, 0.0618
    expected = [m1 + m2 + m3, m3 * l2 + m2 * l2 + m2 * c2, m3 * c3,
                i2 + i3 + m2 * c2**2 + m3 * c3**2 + m2 * l2**2 + m3 * l2**2 + 2 * m2 * c2 * l2,
                m3 * c3 * l2, m3 * c3**2 + i3, 9.75, 83.33]
    np.testing.assert_allclose(p_of(LegParams()), expected, rtol=1e-14)


# --- regressor identity Y p = M v̇ + C v + g + R (Eq. 13) ----------------------------

finite = dict(allow_nan=False, allow_infinity=False)
angles = st.floats(-2 * math.pi, 2 * math.pi, **finite)
rates = st.floats(-20.0, 20.0, **finite)
vec3_angle = st.tuples(st.floats(-0.5, 0.5, **finite), angles, angles)
vec3_rate = st.tuples(rates, rates, rates)
positive = st.floats(0.01, 50.0, **finite)
legs = st.builds(LegParams, m1=positive, m2=positive, m3=positive,
                 l2=st.floats(0.1, 1.0), l3=st.floats(0.1, 1.0),
                 c2=st.floats(0.01, 0.5), c3=st.floats(0.01, 0.6),
                 f=st.floats(0.0, 200.0), b=st.floats(0.0, 30.0),
                 I2z=st.floats(0.001, 1.0), I3z=st.floats(0.001, 1.0))


@settings(max_examples=300, deadline=None, derandomize=True)
@given(leg=legs, q=vec3_angle, dq=vec3_rate, v=vec3_rate,
       dv=st.tuples(*(st.floats(-500.0, 500.0, **finite),) * 3))
def test_regressor_identity(leg, q, dq, v, dv):
    q, dq, v, dv = (np.array(a, dtype=np.float64) for a in (q, dq, v, dv))
    p, m, c, g, r, y = core_terms(leg, q, dq, v, dv)
    lhs = y @ p
    rhs = m @ dv + c @ v + g + r
    scale = 1.0 + np.abs(m) @ np.abs(dv) + np.abs(c) @ np.abs(v) + np.abs(g) + np.abs(r)
    np.testing.assert_array_less(np.abs(lhs - rhs), 1e-12 * scale)


def test_regressor_matches_the_equations_table():
    """Eq. 15 entry by entry (docs/equations.md table), typed here independently."""
    rng = np.random.default_rng(RNG_SEED)
    gravity = 9.81
    for _ in range(20):
        q, dq, v, dv = (rng.uniform(-2, 2, 3) for _ in range(4))
        y = np.empty((3, 8))
        model.regressor(q, dq, v, dv, gravity, y)
        c2, s2, c3, s3 = math.cos(q[1]), math.sin(q[1]), math.cos(q[2]), math.sin(q[2])
        c23, s23 = math.cos(q[1] + q[2]), math.sin(q[1] + q[2])
        a = dv[0] - gravity
        expected = np.zeros((3, 8))
        expected[0, :] = [a, dv[1] * c2 - v[1] * dq[1] * s2,
                          (dv[1] + dv[2]) * c23 - (v[1] * dq[2] + v[1] * dq[1] + v[2] * dq[1]
                                                   + v[2] * dq[2]) * s23,
                          0, 0, 0, 0, np.sign(dq[0])]
        expected[1, :] = [0, a * c2, a * c23, dv[1],
                          (2 * dv[1] + dv[2]) * c3 - (v[1] * dq[2] + v[2] * dq[2] + v[2] * dq[1]) * s3,
                          dv[2], dq[1], 0]
        expected[2, :] = [0, 0, a * c23, 0, dv[1] * c3 + v[1] * dq[1] * s3, dv[1] + dv[2], 0, 0]
        np.testing.assert_allclose(y, expected, rtol=1e-14, atol=1e-14)


# --- M(q) from the geometry ------------------------------------------------------

def com_positions(q, leg: LegParams) -> np.ndarray:
    """(x forward, z down) of the three centres of mass (docs/equations.md reading:
    the thigh's at l2 + c2 from the hip axis, the shank's at c3 beyond the knee)."""
    q1, q2, q3 = q
    knee = np.array([leg.l2 * math.cos(q2), q1 + leg.l2 * math.sin(q2)])
    return np.array([
        [0.0, q1],
        [(leg.l2 + leg.c2) * math.cos(q2), q1 + (leg.l2 + leg.c2) * math.sin(q2)],
        knee + leg.c3 * np.array([math.cos(q2 + q3), math.sin(q2 + q3)]),
    ])


def numeric_jacobian(fun, q, step=1e-6) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    cols = []
    for k in range(q.size):
        dq = np.zeros_like(q)
        dq[k] = step
        cols.append((np.asarray(fun(q + dq)) - np.asarray(fun(q - dq))) / (2 * step))
    return np.stack(cols, axis=-1)


def kinetic_mass_matrix(q, leg: LegParams) -> np.ndarray:
    """M from T = ½ Σ m |J_c q̇|² + ½ I ω², with J_c by finite differences."""
    jac = numeric_jacobian(lambda x: com_positions(x, leg), q)  # (3 bodies, 2, 3)
    masses = (leg.m1, leg.m2, leg.m3)
    m = sum(mass * jac[i].T @ jac[i] for i, mass in enumerate(masses))
    w2, w3 = np.array([0.0, 1.0, 0.0]), np.array([0.0, 1.0, 1.0])
    return m + leg.I2z * np.outer(w2, w2) + leg.I3z * np.outer(w3, w3)


def test_mass_matrix_equals_kinetic_energy_of_the_links():
    rng = np.random.default_rng(RNG_SEED)
    for leg in (LegParams(), LegParams().scaled(0.7), LegParams().scaled(1.3, geometry=True)):
        p = p_of(leg)
        for _ in range(25):
            q = rng.uniform([-0.1, 0.5, -0.5], [0.1, 2.5, 2.0])
            np.testing.assert_allclose(mass_matrix_of(q, p), kinetic_mass_matrix(q, leg),
                                       rtol=1e-7, atol=1e-8)


def test_gravity_is_the_gradient_of_the_potential_and_matches_the_links():
    """g(q) = ∂V/∂q, and V = −g Σ m z_c of the three centres of mass (z down)."""
    rng = np.random.default_rng(RNG_SEED + 1)
    leg = LegParams().scaled(1.2)
    p = p_of(leg)
    for _ in range(25):
        q = rng.uniform([-0.1, 0.5, -0.5], [0.1, 2.5, 2.0])
        z = com_positions(q, leg)[:, 1]
        v_links = -leg.g * float(np.dot([leg.m1, leg.m2, leg.m3], z))
        assert model.potential_energy(q, p, leg.g) == pytest.approx(v_links, rel=1e-12, abs=1e-12)
        grad = numeric_jacobian(lambda x: np.array(model.potential_energy(x, p, leg.g)), q)
        g = np.empty(3)
        model.gravity_vector(q, p, leg.g, g)
        np.testing.assert_allclose(g, grad, rtol=1e-7, atol=1e-7)


def gait_states(gait, n=400):
    grid = gait.grid(n, n / gait.period_s)
    return grid[:, :3]


@pytest.mark.parametrize("scale", [0.7, 1.0, 1.3])
def test_mass_matrix_symmetric_positive_definite_over_the_gait(csu_gait, scale):
    """Along the CSU gait and ±0.4 rad / ±5 cm around it, for the ±30 % plants."""
    rng = np.random.default_rng(RNG_SEED + 2)
    p = p_of(LegParams().scaled(scale))
    base = gait_states(csu_gait)
    around = np.repeat(base, 5, axis=0) + rng.uniform([-0.05, -0.4, -0.4], [0.05, 0.4, 0.4],
                                                      (5 * len(base), 3))
    smallest = np.inf
    for q in np.vstack([base, around]):
        m = mass_matrix_of(q, p)
        assert np.array_equal(m, m.T)
        eig = np.linalg.eigvalsh(m)
        smallest = min(smallest, eig[0])
        assert eig[0] > 0, (q, eig)
    # The smallest eigenvalue is about the knee's m3 c3² + I3z scale, never near zero.
    assert smallest > 0.05


def test_solve_spd3_equals_numpy_solve(csu_gait):
    rng = np.random.default_rng(RNG_SEED + 3)
    p = p_of(LegParams())
    for q in gait_states(csu_gait, 50):
        m = mass_matrix_of(q, p)
        b = rng.normal(size=3) * 100
        x = np.empty(3)
        model.solve_spd3(m, b, x)
        np.testing.assert_allclose(x, np.linalg.solve(m, b), rtol=1e-11, atol=1e-11)
    not_spd = np.diag([1.0, -1.0, 1.0])
    x = np.empty(3)
    model.solve_spd3(not_spd, np.ones(3), x)
    assert not np.all(np.isfinite(x)), "a matrix that is not SPD must give NaN (divergence)"


# --- C(q, q̇) -------------------------------------------------------------------

def random_states(rng, n):
    q = rng.uniform([-0.1, 0.5, -0.5], [0.1, 2.5, 2.0], (n, 3))
    dq = rng.uniform(-8.0, 8.0, (n, 3))
    return q, dq


@pytest.mark.parametrize("scale", [0.7, 1.0, 1.3])
def test_mdot_minus_2c_is_skew_symmetric(scale):
    """Ṁ by central differences of M along q̇: N = Ṁ − 2C must satisfy N + Nᵀ = 0."""
    rng = np.random.default_rng(RNG_SEED + 4)
    p = p_of(LegParams().scaled(scale))
    delta = 1e-6
    for q, dq in zip(*random_states(rng, 60), strict=True):
        m_dot = (mass_matrix_of(q + delta * dq, p) - mass_matrix_of(q - delta * dq, p)) / (2 * delta)
        c = np.empty((3, 3))
        model.coriolis_matrix(q, dq, p, c)
        n = m_dot - 2.0 * c
        assert np.max(np.abs(n + n.T)) < 1e-7 * (1.0 + np.max(np.abs(m_dot)))
        # not trivially zero: the check has something to bite on
        assert np.max(np.abs(c)) > 0


def test_coriolis_vector_equals_christoffel_symbols_of_m():
    """C q̇ = Σ_jk ½(∂M_ij/∂q_k + ∂M_ik/∂q_j − ∂M_jk/∂q_i) q̇_j q̇_k (Lagrange).

    Skew symmetry alone does not pin C; this does (for C q̇, which is what the plant uses).
    """
    rng = np.random.default_rng(RNG_SEED + 5)
    p = p_of(LegParams())
    for q, dq in zip(*random_states(rng, 40), strict=True):
        dm = numeric_jacobian(lambda x: mass_matrix_of(x, p), q)  # dm[i, j, k] = ∂M_ij/∂q_k
        christoffel = 0.5 * (dm + dm.transpose(0, 2, 1) - dm.transpose(2, 1, 0))
        expected = np.einsum("ijk,j,k->i", christoffel, dq, dq)
        c = np.empty((3, 3))
        model.coriolis_matrix(q, dq, p, c)
        np.testing.assert_allclose(c @ dq, expected, rtol=1e-6, atol=1e-6)


def test_friction_vector_coulomb_hip_viscous_thigh_none_at_knee():
    p = p_of(LegParams())
    r = np.empty(3)
    model.friction_vector(np.array([0.3, 2.0, 5.0]), p, r)
    np.testing.assert_allclose(r, [83.33, 9.75 * 2.0, 0.0])
    model.friction_vector(np.array([-1e-3, -1.0, 0.0]), p, r)
    np.testing.assert_allclose(r, [-83.33, -9.75, 0.0])


# --- ground reaction (Eqs. 2–5) ----------------------------------------------------

def foot_position(q, leg: LegParams) -> np.ndarray:
    """(x_f, z_f) of the sole: x forward, z down."""
    q1, q2, q3 = q
    return np.array([leg.l2 * math.cos(q2) + leg.l3 * math.cos(q2 + q3),
                     q1 + leg.l2 * math.sin(q2) + leg.l3 * math.sin(q2 + q3)])


def grf_of(q, leg: LegParams, treadmill: TreadmillParams) -> np.ndarray:
    out = np.empty(2)
    model.ground_reaction(np.asarray(q, dtype=np.float64), leg.as_array(), treadmill.as_array(), out)
    return out


def test_grf_zero_above_the_belt_and_spring_below():
    leg, treadmill = LegParams(), TreadmillParams()
    rng = np.random.default_rng(RNG_SEED + 6)
    seen_contact = seen_free = 0
    for _ in range(400):
        q = rng.uniform([-0.05, 1.0, 0.0], [0.05, 1.9, 1.2])
        depth = foot_position(q, leg)[1] - treadmill.s_z
        assert model.foot_depth(q, leg.l2, leg.l3) == pytest.approx(foot_position(q, leg)[1], abs=1e-15)
        fx, fz = grf_of(q, leg, treadmill)
        if depth <= 0:
            seen_free += 1
            assert fx == 0.0 and fz == 0.0
        else:
            seen_contact += 1
            assert fz == pytest.approx(treadmill.k_b * depth, rel=1e-12)
            assert fx == pytest.approx(treadmill.beta * fz, rel=1e-12)
    assert seen_contact > 20 and seen_free > 20


def test_grf_at_a_known_depth():
    """Leg straight down (q2 = π/2, q3 = 0): the sole is at q1 + l2 + l3 = q1 + 0.952 m."""
    leg = LegParams()
    treadmill = TreadmillParams(s_z=0.9, k_b=40000.0, beta=0.25)
    for q1, depth in ((-0.060, -0.008), (-0.052, 0.0), (-0.0519, 1e-4), (-0.050, 0.002), (-0.040, 0.012)):
        fx, fz = grf_of([q1, math.pi / 2, 0.0], leg, treadmill)
        assert fz == pytest.approx(40000.0 * max(depth, 0.0), rel=1e-9, abs=1e-9)
        assert fx == pytest.approx(0.25 * fz, abs=1e-9)


@pytest.mark.parametrize("scale", [1.0, 1.3])
def test_te_equals_jacobian_transpose_of_the_foot_force(scale):
    leg = LegParams().scaled(scale, geometry=True)
    rng = np.random.default_rng(RNG_SEED + 7)
    for _ in range(40):
        q = rng.uniform([-0.1, 0.5, -0.5], [0.1, 2.5, 2.0])
        fx, fz = rng.uniform(0, 800, 2)
        jac = numeric_jacobian(lambda x: foot_position(x, leg), q)  # (2, 3)
        te = np.empty(3)
        model.grf_joint_torque(q, fx, fz, leg.l2, leg.l3, te)
        np.testing.assert_allclose(te, jac.T @ np.array([fx, fz]), rtol=1e-7, atol=1e-7)


def test_matrices_helper_agrees_with_kernels():
    leg = LegParams()
    q, dq = np.array([0.01, 1.2, 0.3]), np.array([0.1, -1.0, 2.0])
    m, c, g, r = model.matrices(q, dq, leg.as_array())
    _, m2, c2, g2, r2, _ = core_terms(leg, q, dq, dq, dq)
    for a, b in ((m, m2), (c, c2), (g, g2), (r, r2)):
        np.testing.assert_array_equal(a, b)
