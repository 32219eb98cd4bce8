"""The PSO objective over a study spec's scenarios (``tuner pso --scenarios SPEC.yaml``).

Each particle is run on every scenario of the spec (its plants, command delays,
rates, gaits and durations; the spec's own gains are not used: the particles are the
gains), on the backend given (in-process or Dask, ``tuner.study_backend``), and its
cost is

- ``worst``: the largest Cost over the scenarios;
- ``quantile`` q: the q-quantile of the scenarios' Costs, taken as an order
  statistic (numpy's ``inverted_cdf``: the smallest Cost that at least a share q of
  the scenarios stay at or below), so no two Costs are ever interpolated.

A diverged rollout's Cost is +inf: a particle that diverges on any scenario has the
worst-case cost inf, and a quantile cost inf once more than a share 1 − q of its
scenarios diverge. Unlike the graded penalty of ``tuner.objective`` this gives the
swarm no slope inside the unstable region; it says exactly "not stable on the
population" (a PSO whose every particle is inf keeps its first particle as best).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from prosthesis_core.impedance import ImpedanceModel

from .objective import TUNED_ADAPTATION_BOUND
from .study_backend import DEFAULT_CHUNK_ROLLOUTS, InProcess
from .study_spec import StudySpec

SCENARIO_AGGREGATES = ("worst", "quantile")


def scenario_costs(results) -> np.ndarray:
    """Cost of each rollout, +inf where it diverged (or, impossibly, is not finite)."""
    return np.where(results.diverged | ~np.isfinite(results.cost), np.inf, results.cost)


def aggregate_costs(costs: np.ndarray, aggregate: str, quantile: float | None = None) -> np.ndarray:
    """(n, S) costs -> (n,) by their worst or their q-quantile (an order statistic)."""
    if aggregate == "worst":
        return costs.max(axis=1)
    if aggregate == "quantile":
        return np.quantile(costs, quantile, axis=1, method="inverted_cdf")
    raise ValueError(f"aggregate must be one of {SCENARIO_AGGREGATES}, got {aggregate!r}")


@dataclass
class ScenarioObjective:
    """Maps gain vectors (n, 14) to costs (n,) over the spec's scenarios; counts its rollouts."""

    spec: StudySpec
    aggregate: str = "worst"
    quantile: float | None = None
    phi: tuple[float, float, float] = (0.5, 0.5, 0.5)
    impedance: ImpedanceModel = field(default_factory=ImpedanceModel)
    backend: object = field(default_factory=InProcess)
    chunk_rollouts: int = DEFAULT_CHUNK_ROLLOUTS
    rollouts: int = 0
    diverged_rollouts: int = 0

    def __post_init__(self) -> None:
        if self.aggregate not in SCENARIO_AGGREGATES:
            raise ValueError(f"aggregate must be one of {SCENARIO_AGGREGATES}, got {self.aggregate!r}")
        if self.aggregate == "quantile":
            if self.quantile is None or not 0.0 < self.quantile <= 1.0:
                raise ValueError(f"quantile must be in (0, 1], got {self.quantile!r}")
        elif self.quantile is not None:
            raise ValueError("a quantile is given but the aggregate is 'worst'")

    @property
    def scenarios(self) -> int:
        return self.spec.scenarios

    def per_case(self, positions) -> tuple[np.ndarray, np.ndarray]:
        """Costs (+inf where diverged) and divergence flags, both (n, scenarios)."""
        from .study import plan

        positions = np.atleast_2d(np.asarray(positions, dtype=np.float64))
        n = positions.shape[0]
        families = ((self.impedance, self.phi, TUNED_ADAPTATION_BOUND),)
        _, rollout_plan = plan(self.spec, gains=positions, families=families,
                               family=np.zeros(n, dtype=np.int64), margins=False)
        results = rollout_plan.run(self.backend, self.chunk_rollouts)
        self.rollouts += rollout_plan.rollouts
        self.diverged_rollouts += int(np.count_nonzero(results.diverged))
        shape = (n, self.scenarios)
        return scenario_costs(results).reshape(shape), results.diverged.reshape(shape)

    def __call__(self, positions) -> np.ndarray:
        cost, _ = self.per_case(positions)
        return aggregate_costs(cost, self.aggregate, self.quantile)
