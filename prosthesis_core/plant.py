"""The plant: Eq. 1, M q̈ + C q̇ + g + R = u − Te, stepped with fixed-step RK4.

The effort is held constant over each control period (zero-order hold) and the
period is split into a configurable number of RK4 sub-steps. The same kernels run
inside the batched closed loop (:mod:`prosthesis_core.closed_loop`), the ROS sim
node and the rig emulator.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit

from .model import (
    N_PARAMS,
    coriolis_matrix,
    friction_vector,
    gravity_vector,
    grf_joint_torque,
    ground_reaction,
    mass_matrix,
    parameter_vector,
    solve_spd3,
)
from .params import GRAVITY, L2, L3, LegParams, TreadmillParams


@njit(cache=True)
def plant_derivative(x, u, p, leg, treadmill, xdot):
    """ẋ = f(x, u) for x = [q, q̇] (Eq. 1), into xdot (6,)."""
    q = x[:3]
    dq = x[3:]
    grf = np.empty(2)
    te = np.empty(3)
    m = np.empty((3, 3))
    c = np.empty((3, 3))
    g = np.empty(3)
    r = np.empty(3)
    ground_reaction(q, leg, treadmill, grf)
    grf_joint_torque(q, grf[0], grf[1], leg[L2], leg[L3], te)
    mass_matrix(q, p, m)
    coriolis_matrix(q, dq, p, c)
    gravity_vector(q, p, leg[GRAVITY], g)
    friction_vector(dq, p, r)
    rhs = np.empty(3)
    for i in range(3):
        rhs[i] = u[i] - te[i] - g[i] - r[i] - (c[i, 0] * dq[0] + c[i, 1] * dq[1] + c[i, 2] * dq[2])
    xdot[0] = dq[0]
    xdot[1] = dq[1]
    xdot[2] = dq[2]
    solve_spd3(m, rhs, xdot[3:])


@njit(cache=True)
def plant_step(x, u, p, leg, treadmill, period, substeps, x_next):
    """Advance x by one control period with u held, in ``substeps`` RK4 steps."""
    h = period / substeps
    k1 = np.empty(6)
    k2 = np.empty(6)
    k3 = np.empty(6)
    k4 = np.empty(6)
    xs = np.empty(6)
    x_next[:] = x
    for _ in range(substeps):
        plant_derivative(x_next, u, p, leg, treadmill, k1)
        for i in range(6):
            xs[i] = x_next[i] + 0.5 * h * k1[i]
        plant_derivative(xs, u, p, leg, treadmill, k2)
        for i in range(6):
            xs[i] = x_next[i] + 0.5 * h * k2[i]
        plant_derivative(xs, u, p, leg, treadmill, k3)
        for i in range(6):
            xs[i] = x_next[i] + h * k3[i]
        plant_derivative(xs, u, p, leg, treadmill, k4)
        for i in range(6):
            x_next[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])


@dataclass(frozen=True)
class PlantConfig:
    """How the plant is integrated: control period s, RK4 sub-steps per period."""

    rate_hz: float = 1000.0
    substeps: int = 4

    def __post_init__(self) -> None:
        if not (np.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"PlantConfig.rate_hz must be > 0, got {self.rate_hz!r}")
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise ValueError(f"PlantConfig.substeps must be an integer >= 1, got {self.substeps!r}")

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


def leg_dynamics(t: float, x, u, leg: LegParams, treadmill: TreadmillParams) -> np.ndarray:
    """Pure ẋ = f(t, x, u, params) (time-invariant); returns a new array."""
    leg_arr = leg.as_array()
    p = np.empty(N_PARAMS)
    parameter_vector(leg_arr, p)
    xdot = np.empty(6)
    plant_derivative(np.asarray(x, dtype=np.float64), np.asarray(u, dtype=np.float64), p,
                     leg_arr, treadmill.as_array(), xdot)
    return xdot


@dataclass
class PlantSimulator:
    """Stateful fixed-step plant: ``step(u)`` advances one control period.

    After each step ``state`` and ``grf`` (Fx, Fz of Eqs. 3–4, the foot's load on
    the belt) describe the same instant.
    """

    leg: LegParams
    treadmill: TreadmillParams
    config: PlantConfig
    x0: np.ndarray
    state: np.ndarray = field(init=False)
    grf: np.ndarray = field(init=False)
    steps: int = field(init=False, default=0)

    def __post_init__(self) -> None:
        self._leg = self.leg.as_array()
        self._treadmill = self.treadmill.as_array()
        self._p = np.empty(N_PARAMS)
        parameter_vector(self._leg, self._p)
        self._next = np.empty(6)
        self.reset(self.x0)

    def reset(self, x0) -> None:
        x0 = np.asarray(x0, dtype=np.float64)
        if x0.shape != (6,) or not np.all(np.isfinite(x0)):
            raise ValueError(f"initial state must be 6 finite numbers, got {x0!r}")
        self.state = x0.copy()
        self.grf = np.empty(2)
        ground_reaction(self.state[:3], self._leg, self._treadmill, self.grf)
        self.steps = 0

    def step(self, effort) -> None:
        u = np.asarray(effort, dtype=np.float64)
        # The kernel reads u[0..2] unchecked; a short or non-finite effort must not get there.
        if u.shape != (3,) or not np.all(np.isfinite(u)):
            raise ValueError(f"effort must be 3 finite numbers (N, N·m, N·m), got {effort!r}")
        plant_step(self.state, u, self._p, self._leg, self._treadmill,
                   self.config.period_s, self.config.substeps, self._next)
        self.state, self._next = self._next, self.state
        ground_reaction(self.state[:3], self._leg, self._treadmill, self.grf)
        self.steps += 1

    @property
    def time_s(self) -> float:
        return sample_time(self.steps, self.config.rate_hz)


def sample_time(step: int, rate_hz: float) -> float:
    """Time of control sample ``step``; every component uses this one formula."""
    return step / rate_hz
