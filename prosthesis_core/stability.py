"""Why the paper's gains diverge at 1 kHz on the −30% plant: a sampled-data margin.

Near the sliding surface the control law (Eq. 21) acts on the velocity error ė
like a derivative gain: u ≈ … − (M̂ Λ + Kd / φ) ė, since v̇ = q̈r − λė enters
through M̂ and sat(s/φ) = s/φ inside the boundary layer. Held for one period h, the
sampled velocity loop multiplies ė by I − h M⁻¹ (M̂ Λ + Kd/φ) each sample. It is
stable only while every eigenvalue of

    G(q) = h M(q)⁻¹ (M̂(q) Λ + Kd / φ)

stays below 2; beyond, ė flips sign every sample and grows (an oscillation at the
Nyquist frequency), s leaves the boundary layer and the adaptation (Eq. 27) feeds
on it. A lighter plant (smaller M, the −30% case) raises G: the paper's
continuous-time analysis cannot see this.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .controller import ControllerGains
from .gait import GaitReference
from .model import N_PARAMS, mass_matrix, parameter_vector
from .params import LegParams

POSITION_STEP_S = 0.004  # "along the gait": one stride sampled every 4 ms


@njit(cache=True)
def _mass_matrices(positions, leg, out):
    """M(q) at every row of positions (n, 3) into out (n, 3, 3)."""
    p = np.empty(N_PARAMS)
    parameter_vector(leg, p)
    for k in range(positions.shape[0]):
        mass_matrix(positions[k], p, out[k])


def mass_matrices(leg: LegParams, positions: np.ndarray) -> np.ndarray:
    positions = np.ascontiguousarray(np.atleast_2d(positions), dtype=np.float64)
    out = np.empty((positions.shape[0], 3, 3))
    _mass_matrices(positions, leg.as_array(), out)
    return out


def sampled_loop_gains(gains: ControllerGains, plant: LegParams, model: LegParams,
                       positions: np.ndarray, period_s: float,
                       model_mass: np.ndarray | None = None) -> np.ndarray:
    """Largest real eigenvalue of G(q) at each row of positions (n, 3); stable needs < 2.

    ``model_mass``: M̂ at the same positions (``mass_matrices(model, positions)``), for
    callers that evaluate many plants against one model.
    """
    m_true = mass_matrices(plant, positions)
    m_model = mass_matrices(model, positions) if model_mass is None else model_mass
    derivative_gain = m_model @ np.diag(gains.lam) + np.diag(np.array(gains.Kd) / np.array(gains.phi))
    g = period_s * np.linalg.solve(m_true, derivative_gain)
    return np.max(np.linalg.eigvals(g).real, axis=1)


def sampled_loop_gain(gains: ControllerGains, plant: LegParams, model: LegParams,
                      q, period_s: float) -> float:
    """Largest real eigenvalue of G(q) = h M⁻¹ (M̂ Λ + Kd/φ); stable sampling needs < 2."""
    return float(sampled_loop_gains(gains, plant, model, np.asarray(q)[None, :], period_s)[0])


def worst_sampled_loop_gain(gains: ControllerGains, plant: LegParams, model: LegParams,
                            positions: np.ndarray, period_s: float,
                            model_mass: np.ndarray | None = None) -> float:
    """The largest G over a set of joint positions (rows of q), e.g. ``gait_positions``."""
    return float(np.max(sampled_loop_gains(gains, plant, model, positions, period_s, model_mass)))


def gait_positions(gait: GaitReference, step_s: float = POSITION_STEP_S) -> np.ndarray:
    """Joint positions qd along one loop of the gait (the whole of a file followed as given),
    every ``step_s``: (n, 3)."""
    rate = 1.0 / step_s
    span = gait.period_s if gait.period_s is not None else gait.end_s
    return gait.grid(max(1, int(span * rate)), rate)[:, :3]
