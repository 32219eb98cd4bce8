"""The PSO objective: the Cost of Eq. 34 from the core's batched closed loop.

Each call runs every (particle, plant scale) pair as one batch of rollouts in
``prosthesis_core.closed_loop.simulate_batch`` (one compiled loop, parallel over
the cores), at the deployed controller rate, and returns one cost per particle.

Diverged rollouts. Every term of Eqs. 32–33 is an RMS over a maximum, so it lies
in [0, 1] and Cost = CostE + CostU lies in [0, 9] for any rollout that runs to
the end. A rollout that diverges (see ``ClosedLoopSettings``) instead gets

    penalty = 9 · (2 − completed_fraction)      ∈ (9, 18]

finite, above every stable rollout's cost, and graded by how early it diverged:
a rollout that fails at once costs 18, one that fails just before the end about 9.
(Any non-finite cost of a rollout not flagged as diverged would also get 18.)
The grading gives the swarm a slope to climb out of unstable regions.

Robust objective (``scales`` with more than one entry): each particle is run on
every plant scale and the costs are combined with ``aggregate``:
- ``worst`` (default): the maximum over the scales. The goal is gains that stay
  stable and perform across the whole ±30% range, i.e. a guarantee for the worst
  plant; with the penalty above it also ranks every particle that diverges on
  any scale below every particle stable on all of them, which a mean does not
  (a mean lets an excellent nominal cost hide a poor extreme).
- ``mean``: the average over the scales, for expected performance.

Command delays (``command_delays``, beyond the paper): each particle is also run
with its commands applied 0, 1, … periods late (``ClosedLoopSettings.command_delay``),
every delay on every scale, aggregated the same way. A rig behind a network link
applies some commands a period late; the paper's gains leave the limits within
~30 ms of that, gains tuned over delays 0–3 do not.

Where the rollouts run (``backend``): by default one ``simulate_batch`` call per delay
in this process; with a ``tuner.study_backend`` backend (``tuner pso --scheduler``)
the same rollouts go out in chunks, to a Dask cluster for instance, and come back as
the same bits, so a seed gives the same tuning either way.

The PSO tunes the paper's adaptation law: p̂ unbounded (``TUNED_ADAPTATION_BOUND``, the
default of ``simulate_batch``); a gains file may set a bound afterwards.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numba
import numpy as np

from prosthesis_core.closed_loop import BatchResult, ClosedLoopSettings, simulate_batch
from prosthesis_core.gait import GaitReference, load_gait
from prosthesis_core.impedance import ImpedanceModel
from prosthesis_core.params import FACTOR_FIELDS, GEOMETRY_FIELDS

from .study_backend import DEFAULT_CHUNK_ROLLOUTS, RolloutPlan

COST_CEILING = 9.0  # six CostE terms and three CostU terms, each at most 1
NOMINAL_SCALES = (1.0,)
ROBUST_SCALES = (0.7, 1.0, 1.3)
AGGREGATES = ("worst", "mean")
TUNED_ADAPTATION_BOUND = 0.0  # p̂ unbounded, as in the paper (ControllerGains.adaptation_bound)


def penalised_cost(batch: BatchResult) -> np.ndarray:
    """Cost of each rollout, with the divergence penalty of the module docstring
    (``batch``: a BatchResult or anything with its cost, diverged and completed_fraction)."""
    cost = batch.cost
    graded = COST_CEILING * (2.0 - batch.completed_fraction)
    # A non-finite cost without a divergence flag cannot come out of the loop;
    # should it ever, it gets the worst penalty rather than reaching the swarm.
    cost = np.where(np.isfinite(cost), cost, 2.0 * COST_CEILING)
    return np.where(batch.diverged, graded, cost)


@dataclass
class RolloutObjective:
    """Maps gain vectors (n, 14) in PSO order to costs (n,); counts its rollouts."""

    settings: ClosedLoopSettings = field(default_factory=ClosedLoopSettings)
    gait: GaitReference | None = None
    scales: tuple[float, ...] = NOMINAL_SCALES
    aggregate: str = "worst"
    phi: tuple[float, float, float] = (0.5, 0.5, 0.5)
    impedance: ImpedanceModel = field(default_factory=ImpedanceModel)
    command_delays: tuple[int, ...] = ()  # empty: the settings' command_delay alone
    backend: object | None = None  # None: simulate_batch here; else tuner.study_backend's
    chunk_rollouts: int = DEFAULT_CHUNK_ROLLOUTS
    rollouts: int = 0
    diverged_rollouts: int = 0

    def __post_init__(self) -> None:
        self.scales = tuple(float(s) for s in self.scales)
        if not self.scales or any(not (np.isfinite(s) and s > 0) for s in self.scales):
            raise ValueError(f"scales must be a non-empty list of finite numbers > 0, got {self.scales}")
        if self.aggregate not in AGGREGATES:
            raise ValueError(f"aggregate must be one of {AGGREGATES}, got {self.aggregate!r}")
        if self.gait is None:
            self.gait = load_gait()
        self.command_delays = tuple(self.command_delays) or (self.settings.command_delay,)
        for d in self.command_delays:  # ClosedLoopSettings checks each delay
            replace(self.settings, command_delay=d)

    @property
    def cases(self) -> list[tuple[float, int]]:
        """(plant scale, command delay) of each column of ``per_case``."""
        return [(s, d) for d in self.command_delays for s in self.scales]

    def per_case(self, positions) -> tuple[np.ndarray, np.ndarray]:
        """Penalised costs and divergence flags, both (n, len(cases))."""
        positions = np.atleast_2d(np.asarray(positions, dtype=np.float64))
        n, n_scales = positions.shape[0], len(self.scales)
        if self.backend is not None:
            return self._per_case_on_backend(positions)
        # Particle-major: row i * n_scales + j is particle i on scale j.
        gains = np.repeat(positions, n_scales, axis=0)
        scales = np.tile(np.array(self.scales), n)
        costs, diverged = [], []
        for delay in self.command_delays:
            # Rollouts that diverge stop early; hand them out one at a time so
            # no core idles while the other finishes a long list.
            with numba.parallel_chunksize(1):
                batch = simulate_batch(gains, scales, replace(self.settings, command_delay=delay),
                                       self.gait, phi=self.phi, impedance=self.impedance,
                                       adaptation_bound=TUNED_ADAPTATION_BOUND)
            self.rollouts += gains.shape[0]
            self.diverged_rollouts += int(np.count_nonzero(batch.diverged))
            costs.append(penalised_cost(batch).reshape(n, n_scales))
            diverged.append(batch.diverged.reshape(n, n_scales))
        return np.hstack(costs), np.hstack(diverged)

    def _per_case_on_backend(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``per_case`` through a study backend: the same rollouts, so the same bits."""
        n, n_scales, n_delays = positions.shape[0], len(self.scales), len(self.command_delays)
        cases = n_scales * n_delays  # case j * n_scales + i: scale i at delay j
        scale = np.tile(np.array(self.scales), n_delays)
        factors = np.repeat(scale[:, None], len(FACTOR_FIELDS), axis=1)
        if not self.settings.scale_geometry:
            factors[:, [FACTOR_FIELDS.index(g) for g in GEOMETRY_FIELDS]] = 1.0
        plan = RolloutPlan(
            gains=positions, family=np.zeros(n, dtype=np.int64),
            families=((self.impedance, self.phi, TUNED_ADAPTATION_BOUND),),
            scenarios=cases, plant_rows=np.arange(cases).reshape(n_delays, n_scales).T, factors=factors,
            command_delay=np.repeat(np.array(self.command_delays), n_scales),
            rate_hz=np.full(cases, self.settings.rate_hz),
            duration_s=np.full(cases, self.settings.duration_s),
            gait=np.zeros(cases, dtype=np.int64), gaits=(self.gait,), base_settings=self.settings,
            margins=False)
        results = plan.run(self.backend, self.chunk_rollouts)
        self.rollouts += plan.rollouts
        self.diverged_rollouts += int(np.count_nonzero(results.diverged))
        return penalised_cost(results).reshape(n, cases), results.diverged.reshape(n, cases)

    def __call__(self, positions) -> np.ndarray:
        cost, _ = self.per_case(positions)
        return cost.max(axis=1) if self.aggregate == "worst" else cost.mean(axis=1)
