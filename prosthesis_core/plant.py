"""The plant: Eq. 1, M q̈ + C q̇ + g + R = u − Te, stepped with fixed-step RK4.

The effort is held constant over each control period (zero-order hold) and the
period is split into a configurable number of RK4 sub-steps. The same kernels run
inside the batched closed loop (:mod:`prosthesis_core.closed_loop`), the ROS sim
node and the rig emulator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from .bounds import RATE_HZ, SUBSTEPS, bounded, check_fields
from .model import (
    N_PARAMS,
    coriolis_entries,
    friction_entries,
    gravity_entries,
    grf_torque_entries,
    ground_reaction,
    ground_reaction_entries,
    joint_trig,
    mass_entries,
    parameter_vector,
    solve_spd3_entries,
)
from .params import GRAVITY, L2, L3, LegParams, TreadmillParams

_K1, _K2, _K3, _K4, _XS = range(5)  # rows of a plant workspace
PLANT_WORK_ROWS = 5


def plant_workspace() -> np.ndarray:
    """Scratch memory for plant_step (the RK4 stages), reusable across calls."""
    return np.empty((PLANT_WORK_ROWS, 6))


@njit(cache=True)
def plant_derivative(x, u, p, leg, treadmill, xdot):
    """ẋ = f(x, u) for x = [q, q̇] (Eq. 1), into xdot (6,)."""
    dq = x[3:]
    c2, s2, c3, s3, c23, s23 = joint_trig(x)
    fx, fz = ground_reaction_entries(x[0], s2, s23, leg, treadmill)
    te0, te1, te2 = grf_torque_entries(fx, fz, leg[L2], leg[L3], c2, s2, c23, s23)
    m00, m01, m02, m11, m12, m22 = mass_entries(p, c2, c3, c23)
    c01, c02, c11, c12, c21 = coriolis_entries(dq, p, s2, s3, s23)
    g0, g1, g2 = gravity_entries(p, leg[GRAVITY], c2, c23)
    r0, r1, r2 = friction_entries(dq, p)
    rhs0 = u[0] - te0 - g0 - r0 - (c01 * dq[1] + c02 * dq[2])
    rhs1 = u[1] - te1 - g1 - r1 - (c11 * dq[1] + c12 * dq[2])
    rhs2 = u[2] - te2 - g2 - r2 - c21 * dq[1]
    xdot[0] = dq[0]
    xdot[1] = dq[1]
    xdot[2] = dq[2]
    xdot[3], xdot[4], xdot[5] = solve_spd3_entries(m00, m01, m02, m11, m12, m22, rhs0, rhs1, rhs2)


@njit(cache=True)
def plant_step(x, u, p, leg, treadmill, period, substeps, x_next, work):
    """Advance x by one control period with u held, in ``substeps`` RK4 steps.

    ``work`` is scratch from plant_workspace(); x_next may not alias x.
    """
    h = period / substeps
    k1 = work[_K1]
    k2 = work[_K2]
    k3 = work[_K3]
    k4 = work[_K4]
    xs = work[_XS]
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

    rate_hz: float = bounded(1000.0, bound=RATE_HZ)
    substeps: int = bounded(4, bound=SUBSTEPS)

    def __post_init__(self) -> None:
        check_fields(self, {"rate_hz": "rate_hz", "substeps": "substeps"})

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
        self._work = plant_workspace()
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
        # (Three plain checks: numpy's isfinite().all() costs microseconds at 1 kHz.)
        if u.shape != (3,) or not all(map(math.isfinite, u.tolist())):
            raise ValueError(f"effort must be 3 finite numbers (N, N·m, N·m), got {effort!r}")
        plant_step(self.state, u, self._p, self._leg, self._treadmill,
                   self.config.period_s, self.config.substeps, self._next, self._work)
        self.state, self._next = self._next, self.state
        ground_reaction(self.state[:3], self._leg, self._treadmill, self.grf)
        self.steps += 1

    @property
    def time_s(self) -> float:
        return sample_time(self.steps, self.config.rate_hz)


def sample_time(step: int, rate_hz: float) -> float:
    """Time of control sample ``step``; every component uses this one formula."""
    return step / rate_hz


def trial_samples(duration_s: float, rate_hz: float) -> int:
    """Control samples in a trial of ``duration_s``: k = 0 … n − 1."""
    return int(round(duration_s * rate_hz))


def last_sample_time(duration_s: float, rate_hz: float) -> float:
    """Time of a trial's last control sample; inf for a trial without end (duration 0)."""
    if duration_s == 0:
        return math.inf
    return sample_time(trial_samples(duration_s, rate_hz) - 1, rate_hz)
