"""Robust model-reference adaptive impedance controller (Eqs. 8–12, 21, 24, 27).

One sample k of the sampled-data controller, with period h:

    T̂e   = Te(q, measured Fx, Fz)                         Eq. 5
    qr    = qd + ε,  q̇r = q̇d + ε̇,  q̈r = q̈d + ε̈           Eq. 8 (see impedance.py)
    e     = q − qr,  s = ė + λe,  v = q̇r − λe,  v̇ = q̈r − λė   Eqs. 9–11
    u     = Y(q, q̇, v, v̇) p̂ + T̂e − Kd sat(s/φ)            Eq. 21
    s∆    = 0 inside |s| ≤ φ, else s − φ sat(s/φ)           Eq. 24
    p̂    ← p̂ − h μ⁻¹ Yᵀ s∆   (forward Euler of Eq. 27)
    p̂    ← clip(p̂, p̂(0) (1 − b), p̂(0) (1 + b))   only with an adaptation bound b > 0
    [ε, ε̇] ← Φ [ε, ε̇] + Γ T̂e (exact ZOH discretisation of Eq. 8)

The kernel ``controller_step`` is what the ROS controller node, the offline
closed loop and the batched tuner all run.

The adaptation bound (``ControllerGains.adaptation_bound``, not in the paper; 0, the
default, is the paper's law) projects p̂ back into a box around its initial, nominal value
after each update. The boundary layer stops the adaptation while |s| ≤ φ, but a transient
that leaves the layer (commands held through a stall of the loop) runs Eq. 27 with a large
s∆: in a few samples it can drive an entry of p̂ towards zero or below, values no leg has,
and the loop goes unstable at a later heel strike (docs/hardware.md, *A stall's lasting
harm*).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit

from .bounds import bounded, check_fields
from .impedance import ImpedanceModel
from .model import N_PARAMS, grf_joint_torque, parameter_vector, regressor
from .params import GRAVITY, L2, L3, LegParams

# Layout of the per-sample monitor vector (what /controller/state publishes).
MONITOR_FIELDS = ("qr", "dqr", "s", "s_delta", "p_hat")
MONITOR_SLICES = {"qr": slice(0, 3), "dqr": slice(3, 6), "s": slice(6, 9),
                  "s_delta": slice(9, 12), "p_hat": slice(12, 20)}
MONITOR_SIZE = 20


@njit(cache=True)
def controller_step(q, dq, grf_x, grf_z, qd, dqd, ddqd,
                    deviation, p_hat,
                    kd, lam, inv_mu, phi, p_low, p_high,
                    imp_mass, imp_damping, imp_stiffness, ref_phi, ref_gamma,
                    geometry, period, u, monitor):
    """One controller sample; updates ``deviation`` [ε, ε̇] and ``p_hat`` in place.

    ``p_low``/``p_high`` bound every entry of the updated p̂ (±inf: unbounded, the
    paper's law; a non-finite p̂ stays non-finite). ``geometry`` = [l2, l3, g] as the
    controller knows them. Writes the effort into
    u (3,) and qr, q̇r, s, s∆ and the p̂ used for u into monitor (20,).
    """
    te_hat = np.empty(3)
    grf_joint_torque(q, grf_x, grf_z, geometry[0], geometry[1], te_hat)
    qr = np.empty(3)
    dqr = np.empty(3)
    e = np.empty(3)
    de = np.empty(3)
    s = np.empty(3)
    v = np.empty(3)
    dv = np.empty(3)
    for i in range(3):
        eps = deviation[i]
        deps = deviation[3 + i]
        ddeps = -(imp_damping[i] * deps + imp_stiffness[i] * eps + te_hat[i]) / imp_mass[i]
        qr[i] = qd[i] + eps
        dqr[i] = dqd[i] + deps
        ddqr = ddqd[i] + ddeps
        e[i] = q[i] - qr[i]
        de[i] = dq[i] - dqr[i]
        s[i] = de[i] + lam[i] * e[i]
        v[i] = dqr[i] - lam[i] * e[i]
        dv[i] = ddqr - lam[i] * de[i]
    y = np.empty((3, N_PARAMS))
    regressor(q, dq, v, dv, geometry[2], y)
    s_delta = np.empty(3)
    for i in range(3):
        ratio = s[i] / phi[i]
        sat = min(1.0, max(-1.0, ratio))
        acc = te_hat[i] - kd[i] * sat
        for j in range(N_PARAMS):
            acc += y[i, j] * p_hat[j]
        u[i] = acc
        if abs(s[i]) <= phi[i]:
            s_delta[i] = 0.0
        else:
            s_delta[i] = s[i] - phi[i] * sat
        monitor[i] = qr[i]
        monitor[3 + i] = dqr[i]
        monitor[6 + i] = s[i]
        monitor[9 + i] = s_delta[i]
    for j in range(N_PARAMS):
        monitor[12 + j] = p_hat[j]
        grad = y[0, j] * s_delta[0] + y[1, j] * s_delta[1] + y[2, j] * s_delta[2]
        p_hat[j] -= period * inv_mu[j] * grad
        if p_hat[j] < p_low[j]:
            p_hat[j] = p_low[j]
        elif p_hat[j] > p_high[j]:
            p_hat[j] = p_high[j]
    for i in range(3):
        eps = deviation[i]
        deps = deviation[3 + i]
        deviation[i] = ref_phi[i, 0, 0] * eps + ref_phi[i, 0, 1] * deps + ref_gamma[i, 0] * te_hat[i]
        deviation[3 + i] = ref_phi[i, 1, 0] * eps + ref_phi[i, 1, 1] * deps + ref_gamma[i, 1] * te_hat[i]


@dataclass(frozen=True)
class ControllerGains:
    """The 14 tuned design parameters plus the boundary layer φ.

    Kd robust gain (N | N·m), lam sliding-surface slope λ (1/s), mu adaptation
    weights μ (Eq. 27 uses μ⁻¹), phi boundary-layer width (m/s | rad/s, the units of s).
    The ranges (prosthesis_core.bounds) are physical, not the PSO's search box.
    ``adaptation_bound`` b keeps each entry of p̂ within ±b of its nominal value, a
    fraction (module docstring); 0 leaves Eq. 27 unbounded, as the paper does.
    """

    Kd: tuple[float, ...] = bounded(
        no_default=True, low=0, low_open=True, high=1e4, unit="N | N·m", length=3,
        why="the robust term Kd sat(s/φ) alone may not exceed the 1e4 N, N·m beyond which a "
            "closed loop counts as diverged (ClosedLoopSettings.effort_bound)")
    lam: tuple[float, ...] = bounded(
        no_default=True, low=0, low_open=True, high=1e4, unit="1/s", length=3,
        why="the sliding surface s = ė + λe; a slope beyond 1e4 1/s is faster than the fastest "
            "sampled loop (10 kHz)")
    mu: tuple[float, ...] = bounded(
        no_default=True, low=1e-6, high=1e6, unit="", length=N_PARAMS,
        why="μ⁻¹ is Eq. 27's adaptation rate, one per entry of p̂ (units differ per entry, Eq. 14); "
            "the paper's μ are about 0.01 and its search box 0.001-0.01: six orders of magnitude "
            "either side leaves room for any tuning, not for a typo")
    phi: tuple[float, ...] = bounded(
        (0.5, 0.5, 0.5), low=0, low_open=True, high=10, unit="m/s | rad/s", length=3,
        why="the boundary layer of s (a velocity): wider than 10 m/s, 10 rad/s and the robust "
            "term never saturates within the leg's motion")
    adaptation_bound: float = bounded(
        0.0, low=0, high=0.9, unit="",
        why="a fraction of each nominal entry of p̂, 0 for none (the paper's law); every entry is "
            "a mass, moment, inertia or friction of the leg (Eq. 14), all > 0, and a bound of 1 or "
            "more would let one reach zero")

    def __post_init__(self) -> None:
        check_fields(self, {"Kd": "Kd", "lam": "lambda", "mu": "mu", "phi": "phi",
                            "adaptation_bound": "adaptation_bound"})

    def as_vector(self) -> np.ndarray:
        """The PSO's 14-vector order: μ1..8, Kd1..3, λ1..3."""
        return np.concatenate([self.mu, self.Kd, self.lam])

    @classmethod
    def from_vector(cls, vector, phi=(0.5, 0.5, 0.5)) -> ControllerGains:
        vector = np.asarray(vector, dtype=np.float64)
        if vector.shape != (14,):
            raise ValueError(f"a gain vector has 14 entries (mu 8, Kd 3, lambda 3), got {vector.shape}")
        return cls(Kd=vector[8:11], lam=vector[11:14], mu=vector[:8], phi=phi)

    def to_dict(self) -> dict:
        return {"Kd": list(self.Kd), "lambda": list(self.lam), "mu": list(self.mu),
                "phi": list(self.phi), "adaptation_bound": self.adaptation_bound}


PAPER_GAINS = ControllerGains(
    Kd=(89.0, 117.0, 103.0),
    lam=(105.0, 121.0, 98.0),
    mu=(0.013, 0.010, 0.011, 0.015, 0.015, 0.014, 0.019, 0.01),
)


@dataclass(frozen=True)
class ControllerConfig:
    """Everything the controller is built from.

    ``model`` is the controller's (nominal) knowledge of the leg: it sets p̂(0)
    (Eq. 14 at nominal values, docs/equations.md reading) and the geometry used for T̂e.
    """

    gains: ControllerGains = PAPER_GAINS
    impedance: ImpedanceModel = field(default_factory=ImpedanceModel)
    model: LegParams = field(default_factory=LegParams)
    rate_hz: float = 1000.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"controller rate_hz must be > 0, got {self.rate_hz!r}")

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    def initial_parameter_estimate(self) -> np.ndarray:
        p = np.empty(N_PARAMS)
        parameter_vector(self.model.as_array(), p)
        return p

    def parameter_box(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) for p̂: its initial estimate ± ``gains.adaptation_bound`` of it,
        or ±inf everywhere without a bound."""
        return parameter_box(self.initial_parameter_estimate(), self.gains.adaptation_bound)

    def geometry(self) -> np.ndarray:
        leg = self.model.as_array()
        return np.array([leg[L2], leg[L3], leg[GRAVITY]])


def parameter_box(p_hat0: np.ndarray, bound: float) -> tuple[np.ndarray, np.ndarray]:
    """The adaptation bound's box around ``p_hat0`` (any shape); ±inf for bound 0."""
    if bound == 0.0:
        return np.full_like(p_hat0, -np.inf), np.full_like(p_hat0, np.inf)
    half = bound * np.abs(p_hat0)
    return p_hat0 - half, p_hat0 + half


class AdaptiveImpedanceController:
    """Stateful controller stepped at a fixed period (``ControllerConfig.rate_hz``).

    Call ``step`` once per sample with the measured state, the measured GRF
    (Fx, Fz as in Eqs. 3–5) and the desired trajectory at that sample.
    """

    def __init__(self, config: ControllerConfig) -> None:
        self.config = config
        gains = config.gains
        self._kd = np.array(gains.Kd)
        self._lam = np.array(gains.lam)
        self._inv_mu = 1.0 / np.array(gains.mu)
        self._phi = np.array(gains.phi)
        self._p_low, self._p_high = config.parameter_box()
        imp = config.impedance
        self._imp_mass = np.array(imp.mass)
        self._imp_damping = np.array(imp.damping)
        self._imp_stiffness = np.array(imp.stiffness)
        self._ref_phi, self._ref_gamma = imp.discretise(config.period_s)
        self._geometry = config.geometry()
        self._effort = np.zeros(3)
        self.monitor = np.zeros(MONITOR_SIZE)
        self.reset()

    def reset(self) -> None:
        """qr(0) = qd(0), q̇r(0) = q̇d(0), p̂(0) = nominal p."""
        self.deviation = np.zeros(6)
        self.p_hat = self.config.initial_parameter_estimate()
        self.steps = 0

    def preview(self, q, dq, grf, qd, dqd, ddqd) -> np.ndarray:
        """The effort ``step`` would give for this sample (and ``monitor`` for it), the
        controller's state (ε, ε̇, p̂, steps) left as it was."""
        controller_step(q, dq, float(grf[0]), float(grf[1]), qd, dqd, ddqd,
                        self.deviation.copy(), self.p_hat.copy(),
                        self._kd, self._lam, self._inv_mu, self._phi, self._p_low, self._p_high,
                        self._imp_mass, self._imp_damping, self._imp_stiffness,
                        self._ref_phi, self._ref_gamma, self._geometry,
                        self.config.period_s, self._effort, self.monitor)
        return self._effort.copy()

    def step(self, q, dq, grf, qd, dqd, ddqd) -> np.ndarray:
        """Effort u for this sample (a new array); advances the controller state."""
        controller_step(q, dq, float(grf[0]), float(grf[1]), qd, dqd, ddqd,
                        self.deviation, self.p_hat,
                        self._kd, self._lam, self._inv_mu, self._phi, self._p_low, self._p_high,
                        self._imp_mass, self._imp_damping, self._imp_stiffness,
                        self._ref_phi, self._ref_gamma, self._geometry,
                        self.config.period_s, self._effort, self.monitor)
        self.steps += 1
        return self._effort.copy()
