"""Target impedance model, Eq. 8, and its exact zero-order-hold discretisation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from prosthesis_core.impedance import ImpedanceModel, expm


def rk4_deviation(m, b, k, te, x0, duration, steps):
    """Fine RK4 of Mr ε̈ + Br ε̇ + Kr ε = −Te (one joint) with Te held.

    x0 (n, 2) and te (n,) run n cases at once.
    """
    te = np.asarray(te, dtype=float)

    def f(x):
        return np.stack([x[:, 1], -(b * x[:, 1] + k * x[:, 0] + te) / m], axis=1)

    x, h = np.array(x0, dtype=float).reshape(-1, 2), duration / steps
    for _ in range(steps):
        k1 = f(x)
        k2 = f(x + h / 2 * k1)
        k3 = f(x + h / 2 * k2)
        k4 = f(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


@pytest.mark.parametrize("rate_hz", [100.0, 1000.0, 10000.0])
def test_exact_discretisation_equals_fine_rk4(rate_hz):
    imp = ImpedanceModel()
    period = 1.0 / rate_hz
    phi, gamma = imp.discretise(period)
    assert phi.shape == (3, 2, 2) and gamma.shape == (3, 2)
    rng = np.random.default_rng(8)
    for j, (m, b, k) in enumerate(zip(imp.mass, imp.damping, imp.stiffness, strict=True)):
        x0 = rng.normal(size=(4, 2)) * [1e-3, 1e-1]
        te = rng.uniform(-500, 500, 4)
        exact = x0 @ phi[j].T + np.outer(te, gamma[j])
        # 4000 RK4 steps per period: h·947 rad/s ≤ 2.4e-3, local error ~1e-15
        fine = rk4_deviation(m, b, k, te, x0, period, 4000)
        scale = np.abs(fine) + np.abs(x0) + np.abs(te)[:, None] / k
        np.testing.assert_array_less(np.abs(exact - fine), 1e-10 * scale + 1e-15)


def test_many_steps_agree_with_rk4_and_settle_at_minus_te_over_k():
    """50 samples at 1 kHz with a constant Te, then the static deflection ε = −Te/Kr."""
    imp = ImpedanceModel()
    phi, gamma = imp.discretise(1e-3)
    te = np.array([600.0, -40.0, 25.0])
    for j, (m, b, k) in enumerate(zip(imp.mass, imp.damping, imp.stiffness, strict=True)):
        x = np.zeros(2)
        for _ in range(50):
            x = phi[j] @ x + gamma[j] * te[j]
        fine = rk4_deviation(m, b, k, [te[j]], np.zeros(2), 0.05, 10000)[0]
        np.testing.assert_allclose(x, fine, rtol=1e-9, atol=1e-14)
        for _ in range(5000):
            x = phi[j] @ x + gamma[j] * te[j]
        np.testing.assert_allclose(x, [-te[j] / k, 0.0], rtol=1e-9, atol=1e-12)


def test_poles_are_the_papers():
    """−52/−947 rad/s (hip), −27/−72 rad/s (thigh, knee), as the paper rounds them."""
    poles = ImpedanceModel().poles()
    np.testing.assert_allclose(poles[0], [-947.2136, -52.7864], rtol=1e-6)
    np.testing.assert_allclose(poles[1], [-72.3607, -27.6393], rtol=1e-6)
    np.testing.assert_allclose(poles[2], poles[1])
    assert [math.trunc(p) for p in poles[0]] == [-947, -52]
    assert [math.trunc(p) for p in poles[1]] == [-72, -27]


def test_discrete_poles_are_exp_of_the_continuous_ones():
    imp = ImpedanceModel()
    phi, _ = imp.discretise(1e-3)
    for j in range(3):
        np.testing.assert_allclose(np.sort(np.linalg.eigvals(phi[j]).real),
                                   np.sort(np.exp(imp.poles()[j] * 1e-3)), rtol=1e-12)


def test_expm_against_closed_forms():
    a = np.array([[0.0, 1.0], [-1.0, 0.0]]) * 2.5  # rotation
    np.testing.assert_allclose(expm(a), [[math.cos(2.5), math.sin(2.5)], [-math.sin(2.5), math.cos(2.5)]],
                               atol=1e-14)
    d = np.diag([-947.0, -3.0, 0.0]) * 1e-3
    np.testing.assert_allclose(expm(d), np.diag(np.exp(np.diag(d))), rtol=1e-14)
    np.testing.assert_array_equal(expm(np.zeros((3, 3))), np.eye(3))


@pytest.mark.parametrize("name", ["mass", "damping", "stiffness"])
@pytest.mark.parametrize("bad", [(0.0, 1.0, 1.0), (1.0, -1.0, 1.0), (1.0, math.nan, 1.0), (1.0, 1.0)])
def test_impedance_model_rejects_bad_values(name, bad):
    with pytest.raises(ValueError, match=rf"ImpedanceModel\.{name}"):
        ImpedanceModel(**{name: bad})
