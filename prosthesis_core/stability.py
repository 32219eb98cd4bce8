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

from .controller import ControllerGains
from .model import matrices
from .params import LegParams


def sampled_loop_gain(gains: ControllerGains, plant: LegParams, model: LegParams,
                      q, period_s: float) -> float:
    """Largest real eigenvalue of G(q) = h M⁻¹ (M̂ Λ + Kd/φ); stable sampling needs < 2."""
    zero = np.zeros(3)
    m_true, *_ = matrices(q, zero, plant.as_array())
    m_model, *_ = matrices(q, zero, model.as_array())
    derivative_gain = m_model @ np.diag(gains.lam) + np.diag(np.array(gains.Kd) / np.array(gains.phi))
    return float(np.max(np.linalg.eigvals(period_s * np.linalg.solve(m_true, derivative_gain)).real))


def worst_sampled_loop_gain(gains: ControllerGains, plant: LegParams, model: LegParams,
                            positions: np.ndarray, period_s: float) -> float:
    """The largest G over a set of joint positions (rows of q), e.g. along the gait."""
    return max(sampled_loop_gain(gains, plant, model, q, period_s) for q in positions)
