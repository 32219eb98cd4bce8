"""Offline sampled-data closed loop: controller at its real rate, plant in between.

One compiled loop serves a single rollout and a whole swarm: rollouts form a
leading batch dimension and run in parallel over the machine's cores. A single
``simulate`` call is a batch of one that also records the trajectories.

Sample k (t_k = k / rate): the plant state x_k and its GRF are measured, the
controller computes u_k from them and the reference at t_k, the cost accumulates
(x_k − r_k, u_k), and the plant integrates [t_k, t_k+1] with u_k held.

With ``command_delay`` d > 0 (beyond the paper) the plant integrates [t_k, t_k+1]
with u_{k−d} instead (zero effort before the first command arrives) and the cost
takes that applied effort: a rig that applies each command from a later tick, as
over a network link to a real-time target.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from .bounds import SCALE, bound_of, bounded, check_fields
from .controller import (
    MONITOR_SIZE,
    MONITOR_SLICES,
    PAPER_GAINS,
    ControllerConfig,
    ControllerGains,
    controller_step,
    parameter_box,
)
from .cost import ACC_SIZE, TableII, accumulate_sample
from .gait import GaitProvenance, GaitReference, load_gait
from .impedance import ImpedanceModel
from .model import N_PARAMS, ground_reaction, parameter_vector
from .params import PAPER_X0, LegParams, TreadmillParams
from .plant import PLANT_WORK_ROWS, PlantConfig, last_sample_time, plant_step, sample_time, trial_samples

X0_CHOICES = ("desired", "paper")


@dataclass(frozen=True)
class ClosedLoopSettings:
    """How a trial is run.

    A rollout is declared diverged when its state goes non-finite, the hip leaves
    ±``hip_travel_bound_m``, or an effort exceeds ``effort_bound`` (N, N·m, N·m):
    ten times anything the paper's trial commands. ``command_delay``: control periods
    between a sample and the period its command is applied over (0: the paper's loop).
    """

    rate_hz: float = 1000.0
    duration_s: float = 4.0
    substeps: int = 4
    scale: float = bounded(1.0, bound=SCALE)
    scale_geometry: bool = False
    x0: str = "desired"
    effort_bound: tuple[float, float, float] = (1.0e4, 1.0e4, 1.0e4)
    hip_travel_bound_m: float = 0.5
    command_delay: int = 0

    def __post_init__(self) -> None:
        check_fields(self, {"scale": "scale"})
        for name in ("rate_hz", "duration_s", "hip_travel_bound_m"):
            object.__setattr__(self, name, float(getattr(self, name)))
        object.__setattr__(self, "effort_bound", tuple(float(b) for b in self.effort_bound))
        PlantConfig(self.rate_hz, self.substeps)  # validates rate and sub-steps
        if not (np.isfinite(self.duration_s) and self.duration_s > 0):
            raise ValueError(f"duration_s must be > 0, got {self.duration_s!r}")
        if self.x0 not in X0_CHOICES:
            raise ValueError(f"x0 must be one of {X0_CHOICES}, got {self.x0!r}")
        if not (isinstance(self.command_delay, int) and not isinstance(self.command_delay, bool)
                and self.command_delay >= 0):
            raise ValueError(f"command_delay must be an integer >= 0, got {self.command_delay!r}")
        if self.n_samples < 1:
            raise ValueError("duration_s * rate_hz must give at least one sample")
        if self.command_delay >= self.n_samples:
            raise ValueError(f"command_delay must be shorter than the trial's {self.n_samples} samples, got "
                             f"{self.command_delay} (a delay that long applies no command at all)")

    @property
    def n_samples(self) -> int:
        return trial_samples(self.duration_s, self.rate_hz)

    @property
    def last_sample_s(self) -> float:
        """The reference must reach this time (the trial's last control sample)."""
        return last_sample_time(self.duration_s, self.rate_hz)

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    def memory_bytes(self, recorded: bool) -> int:
        """What one trial holds in memory: the reference grid (9 floats a sample), and for
        a recorded trial (``simulate``) its logs and result (32 floats a sample)."""
        return self.n_samples * 8 * (9 + (32 if recorded else 0))

    def initial_state(self, gait: GaitReference) -> np.ndarray:
        return np.array(PAPER_X0) if self.x0 == "paper" else gait.sample(0.0)[:6]

    def to_dict(self) -> dict:
        return {"rate_hz": self.rate_hz, "scale": self.scale, "duration_s": self.duration_s,
                "substeps": self.substeps, "scale_geometry": self.scale_geometry, "x0": self.x0,
                "command_delay": self.command_delay}


@njit(cache=True)
def _rollout(x0, leg, treadmill, p_hat0, kd, lam, inv_mu, phi, p_low, p_high,
             imp_mass, imp_damping, imp_stiffness, ref_phi, ref_gamma, geometry,
             reference, period, substeps, command_delay, effort_bound, hip_travel_bound, record,
             acc, x_log, u_log, grf_log, monitor_log):
    """One trial; returns the sample at which it diverged, or −1."""
    p_true = np.empty(N_PARAMS)
    parameter_vector(leg, p_true)
    x = x0.copy()
    q, dq = x[:3], x[3:]
    x_next = np.empty(6)
    plant_work = np.empty((PLANT_WORK_ROWS, 6))
    grf = np.empty(2)
    u = np.empty(3)
    # Commands in flight: slot k mod (d + 1) gets u_k, slot (k + 1) mod (d + 1) holds
    # u_{k−d}, the one applied now (zeros until the first command arrives).
    in_flight = np.zeros((command_delay + 1, 3))
    monitor = np.empty(MONITOR_SIZE)
    deviation = np.zeros(6)
    p_hat = p_hat0.copy()
    for k in range(reference.shape[0]):
        ground_reaction(q, leg, treadmill, grf)
        r = reference[k]
        controller_step(q, dq, grf[0], grf[1], r[:3], r[3:6], r[6:9],
                        deviation, p_hat, kd, lam, inv_mu, phi, p_low, p_high,
                        imp_mass, imp_damping, imp_stiffness, ref_phi, ref_gamma,
                        geometry, period, u, monitor)
        for j in range(3):
            if not (abs(u[j]) <= effort_bound[j]):
                return k
        applied = u
        if command_delay > 0:
            in_flight[k % (command_delay + 1)] = u
            applied = in_flight[(k + 1) % (command_delay + 1)]
        if record:
            x_log[k] = x
            u_log[k] = applied
            grf_log[k] = grf
            monitor_log[k] = monitor
        accumulate_sample(acc, x, r, applied)
        plant_step(x, applied, p_true, leg, treadmill, period, substeps, x_next, plant_work)
        for i in range(6):
            if not np.isfinite(x_next[i]):
                return k + 1
        if abs(x_next[0]) > hip_travel_bound:
            return k + 1
        x[:] = x_next
    return -1


@njit(parallel=True, cache=True)
def _run_batch(x0, legs, treadmill, p_hat0, kd, lam, inv_mu, phi, p_low, p_high,
               imp_mass, imp_damping, imp_stiffness, ref_phi, ref_gamma, geometry,
               reference, period, substeps, command_delay, effort_bound, hip_travel_bound, record,
               acc, diverged_step, x_log, u_log, grf_log, monitor_log):
    """``_rollout`` for every row of the batch, spread over the cores."""
    for b in prange(x0.shape[0]):
        diverged_step[b] = _rollout(
            x0[b], legs[b], treadmill, p_hat0[b], kd[b], lam[b], inv_mu[b], phi[b], p_low[b], p_high[b],
            imp_mass, imp_damping, imp_stiffness, ref_phi, ref_gamma, geometry,
            reference, period, substeps, command_delay, effort_bound, hip_travel_bound, record,
            acc[b], x_log[b], u_log[b], grf_log[b], monitor_log[b])


@dataclass(frozen=True)
class ClosedLoopResult:
    """One recorded trial (like python-control's TimeResponseData: named arrays).

    Arrays have one row per control sample that ran before any divergence.
    """

    t: np.ndarray  # (n,) s
    x: np.ndarray  # (n, 6) [q, q̇]
    reference: np.ndarray  # (n, 9) [qd, q̇d, q̈d]
    u: np.ndarray  # (n, 3) effort applied over [t_k, t_k+1) (u_{k−d} with a command delay d)
    grf: np.ndarray  # (n, 2) Fx, Fz at x_k
    qr: np.ndarray  # (n, 3) reference model
    dqr: np.ndarray
    s: np.ndarray  # (n, 3) sliding variable, Eq. 9
    s_delta: np.ndarray  # (n, 3) Eq. 24
    p_hat: np.ndarray  # (n, 8) estimate used at each sample
    p_true: np.ndarray  # (8,) the plant's actual p
    table: TableII
    diverged: bool
    diverged_at: float | None
    settings: ClosedLoopSettings
    gait: GaitProvenance | None = None  # where the reference came from

    def summary(self) -> dict:
        """The keys of ``tuner evaluate --json``."""
        return {**self.table.result_dict(self.diverged), "diverged": self.diverged,
                "diverged_at": self.diverged_at, **self.settings.to_dict(),
                "gait": self.gait.to_dict() if self.gait is not None else None}


@dataclass(frozen=True)
class BatchResult:
    """Per-rollout costs of a batch; rows follow the order of the inputs."""

    tables: list[TableII]
    diverged_at: np.ndarray  # (B,) s, NaN where the rollout did not diverge
    completed_fraction: np.ndarray  # (B,) share of the trial run before divergence

    @property
    def diverged(self) -> np.ndarray:
        return ~np.isnan(self.diverged_at)

    @property
    def cost(self) -> np.ndarray:
        return np.array([t.cost for t in self.tables])


def plant_for(settings: ClosedLoopSettings, scale: float, leg: LegParams) -> LegParams:
    return leg.scaled(scale, geometry=settings.scale_geometry)


def simulate_batch(gain_vectors, scales=None, settings: ClosedLoopSettings = ClosedLoopSettings(),
                   gait: GaitReference | None = None, *, phi=(0.5, 0.5, 0.5),
                   adaptation_bound: float = 0.0, leg: LegParams = LegParams(),
                   treadmill: TreadmillParams = TreadmillParams(),
                   impedance: ImpedanceModel = ImpedanceModel(), record: bool = False,
                   plants: Sequence[LegParams] | None = None):
    """Run B rollouts at once: gain_vectors (B, 14) in PSO order, and either scales (B,)
    of ``leg`` (``plant_for``) or ``plants``, the B plants themselves (e.g. from
    ``LegParams.with_factors``). ``leg`` is what the controller knows either way.
    ``phi`` and ``adaptation_bound`` are ControllerGains' (the same for every rollout).

    Returns a BatchResult, and with ``record`` also the raw logs (dict of arrays).
    ``settings.scale`` is ignored here: each rollout has its own plant. Every rollout
    is independent of the others in its batch: the same row gives the same bits in
    any batch.
    """
    gain_vectors = np.atleast_2d(np.asarray(gain_vectors, dtype=np.float64))
    # The compiled loop does not bounds-check: a short row would read past its end.
    if gain_vectors.ndim != 2 or gain_vectors.shape[1] != 14:
        raise ValueError(f"gain_vectors must be (B, 14) (mu 8, Kd 3, lambda 3), got {gain_vectors.shape}")
    if (scales is None) == (plants is None):
        raise ValueError("give the plants as scales or as plants, one of the two")
    if plants is not None:
        plants = list(plants)
        if len(plants) != gain_vectors.shape[0] or not all(isinstance(p, LegParams) for p in plants):
            raise ValueError(f"plants must be {gain_vectors.shape[0]} LegParams, one per gain vector")
    else:
        scales = np.asarray(scales, dtype=np.float64)
        if scales.ndim > 1 or scales.size not in (1, gain_vectors.shape[0]):
            raise ValueError(f"scales must be one number or {gain_vectors.shape[0]}, "
                             f"got shape {scales.shape}")
        scales = np.broadcast_to(scales.reshape(-1), (gain_vectors.shape[0],))
        plants = [plant_for(settings, s, leg) for s in scales]
    phi_arr = np.asarray(phi, dtype=np.float64)
    if phi_arr.shape != (3,) or not np.all(np.isfinite(phi_arr)) or np.any(phi_arr <= 0):
        raise ValueError(f"phi must be 3 finite numbers > 0, got {phi!r}")
    adaptation_bound = bound_of(ControllerGains, "adaptation_bound").check("adaptation_bound",
                                                                           adaptation_bound)
    n_batch, n_samples = gain_vectors.shape[0], settings.n_samples
    gait = gait if gait is not None else load_gait()
    config = ControllerConfig(impedance=impedance, model=leg, rate_hz=settings.rate_hz)
    ref_phi, ref_gamma = impedance.discretise(settings.period_s)
    reference = gait.grid(n_samples, settings.rate_hz)
    legs = np.stack([p.as_array() for p in plants])
    x0 = np.tile(settings.initial_state(gait), (n_batch, 1))
    p_hat0 = np.tile(config.initial_parameter_estimate(), (n_batch, 1))
    mu = gain_vectors[:, :8]
    if np.any(~np.isfinite(gain_vectors)) or np.any(gain_vectors <= 0):
        raise ValueError("every gain (mu, Kd, lambda) must be finite and > 0")
    phi = np.tile(np.asarray(phi, dtype=np.float64), (n_batch, 1))
    acc = np.zeros((n_batch, ACC_SIZE))
    diverged_step = np.empty(n_batch, dtype=np.int64)
    n_log = n_samples if record else 0
    logs = {"x": np.full((n_batch, n_log, 6), np.nan), "u": np.full((n_batch, n_log, 3), np.nan),
            "grf": np.full((n_batch, n_log, 2), np.nan),
            "monitor": np.full((n_batch, n_log, MONITOR_SIZE), np.nan)}
    _run_batch(x0, legs, treadmill.as_array(), p_hat0,
               np.ascontiguousarray(gain_vectors[:, 8:11]), np.ascontiguousarray(gain_vectors[:, 11:14]),
               np.ascontiguousarray(1.0 / mu), phi, *parameter_box(p_hat0, adaptation_bound),
               np.array(impedance.mass), np.array(impedance.damping), np.array(impedance.stiffness),
               ref_phi, ref_gamma, config.geometry(), reference, settings.period_s,
               settings.substeps, settings.command_delay,
               np.array(settings.effort_bound, dtype=np.float64),
               settings.hip_travel_bound_m, record,
               acc, diverged_step, logs["x"], logs["u"], logs["grf"], logs["monitor"])
    diverged_at = np.array([sample_time(int(k), settings.rate_hz) if k >= 0 else np.nan
                            for k in diverged_step])
    completed = np.where(diverged_step >= 0, diverged_step / n_samples, 1.0)
    result = BatchResult([TableII.from_accumulator(a) for a in acc], diverged_at, completed)
    if record:
        logs.update(reference=reference, legs=legs, diverged_step=diverged_step)
        return result, logs
    return result


def simulate(gains: ControllerGains = PAPER_GAINS,
             settings: ClosedLoopSettings = ClosedLoopSettings(),
             gait: GaitReference | None = None, *, leg: LegParams = LegParams(),
             treadmill: TreadmillParams = TreadmillParams(),
             impedance: ImpedanceModel = ImpedanceModel()) -> ClosedLoopResult:
    """One recorded trial at ``settings.scale``: a batch of one."""
    gait = gait if gait is not None else load_gait()
    batch, logs = simulate_batch(gains.as_vector()[None, :], [settings.scale], settings, gait,
                                 phi=gains.phi, adaptation_bound=gains.adaptation_bound,
                                 leg=leg, treadmill=treadmill,
                                 impedance=impedance, record=True)
    step = int(logs["diverged_step"][0])
    n = settings.n_samples if step < 0 else step
    monitor = logs["monitor"][0, :n]
    p_true = np.empty(N_PARAMS)
    parameter_vector(logs["legs"][0], p_true)
    diverged_at = None if step < 0 else float(batch.diverged_at[0])
    return ClosedLoopResult(
        t=np.array([sample_time(k, settings.rate_hz) for k in range(n)]),
        x=logs["x"][0, :n], reference=logs["reference"][:n], u=logs["u"][0, :n],
        grf=logs["grf"][0, :n],
        **{name: monitor[:, sl] for name, sl in MONITOR_SLICES.items()},
        p_true=p_true, table=batch.tables[0], diverged=step >= 0, diverged_at=diverged_at,
        settings=settings, gait=gait.provenance)
