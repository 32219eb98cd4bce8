"""Particle swarm optimisation of the 14 controller gains (paper, PSO section).

Two layers, as in pyswarms' backend: pure vectorised operators on a swarm
record (every operator returns a new record, nothing is modified in place), and
a thin loop, ``optimise``, that strings them together. The objective maps
positions (n_particles, dims) to costs (n_particles,); randomness comes only
from the ``numpy.random.Generator`` passed in, so a seed fixes the result.

The update is the constriction form of Clerc and Kennedy with the paper's
settings (docs/equations.md reading): φ = φ1 + φ2 = 4.1, χ = 2 / (φ − 2 + √(φ² − 4φ))
≈ 0.7298; inertia w starts at χ and is multiplied by the damping (0.9) after
every generation; c1 = χ φ1, c2 = χ φ2;

    v ← clip(w v + c1 r1 (p_best − x) + c2 r2 (g_best − x), ±v_max)
    x ← x + v;  a coordinate that leaves the box is put on the bound and its
    velocity reversed ("velocity mirror")

with r1, r2 ~ U(0, 1) drawn per particle and dimension and v_max = 0.1 × (upper − lower).

Generations: ``iterations`` counts evaluated generations, the random initial
one included, so the paper's 72 × 20 is 1440 objective evaluations and the
history's first entry is the first generation's best (the paper's 3.33).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

# The paper's search box, PSO order μ1..8, Kd1..3, λ1..3.
MU_BOUNDS = (0.001, 0.01)
KD_BOUNDS = (50.0, 150.0)
LAMBDA_BOUNDS = (50.0, 150.0)
DIMENSION_NAMES = tuple(f"mu{i}" for i in range(1, 9)) + ("Kd1", "Kd2", "Kd3",
                                                         "lambda1", "lambda2", "lambda3")


def paper_bounds(mu=MU_BOUNDS, kd=KD_BOUNDS, lam=LAMBDA_BOUNDS) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds (14,) from the (low, high) of each gain group."""
    lower = np.array([mu[0]] * 8 + [kd[0]] * 3 + [lam[0]] * 3, dtype=np.float64)
    upper = np.array([mu[1]] * 8 + [kd[1]] * 3 + [lam[1]] * 3, dtype=np.float64)
    return lower, upper


def _default_lower() -> tuple[float, ...]:
    return tuple(paper_bounds()[0])


def _default_upper() -> tuple[float, ...]:
    return tuple(paper_bounds()[1])


MAX_PARTICLES = 10_000
MAX_GENERATIONS = 10_000
MAX_RATE = 10.0  # phi1, phi2: chi = 2 / |2 - phi - sqrt(phi² - 4 phi)| >= 0.05 for phi1 + phi2 <= 20


@dataclass(frozen=True)
class PSOOptions:
    """The optimiser's settings; the defaults are the paper's."""

    population: int = 72
    iterations: int = 20  # evaluated generations, the initial one included
    phi1: float = 2.05  # cognitive
    phi2: float = 2.05  # social
    inertia_damping: float = 0.9  # w ← damping · w after each generation
    velocity_fraction: float = 0.1  # v_max = fraction · (upper − lower)
    lower: tuple[float, ...] = _default_lower()
    upper: tuple[float, ...] = _default_upper()

    def __post_init__(self) -> None:
        for name in ("population", "iterations"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool):
                raise TypeError(f"PSOOptions.{name} must be an integer, got {value!r}")
            object.__setattr__(self, name, int(value))
        if self.population < 2:
            raise ValueError(f"population must be >= 2 (a swarm needs neighbours), got {self.population}")
        if self.population > MAX_PARTICLES:
            raise ValueError(f"population must be <= {MAX_PARTICLES} ({MAX_PARTICLES} rollouts of each case "
                             f"a generation already take minutes here), got {self.population}")
        if self.iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {self.iterations}")
        if self.iterations > MAX_GENERATIONS:
            raise ValueError(f"iterations must be <= {MAX_GENERATIONS} (the paper's converges in 20), "
                             f"got {self.iterations}")
        for name in ("phi1", "phi2", "inertia_damping", "velocity_fraction"):
            value = float(getattr(self, name))
            if not math.isfinite(value) or value <= 0:
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
            object.__setattr__(self, name, value)
        for name in ("phi1", "phi2"):
            if getattr(self, name) > MAX_RATE:
                raise ValueError(f"{name} must be <= {MAX_RATE:g} (beyond, the constriction factor chi "
                                 f"falls below 0.05 and the swarm stops where it starts), got "
                                 f"{getattr(self, name):g}")
        if self.phi1 + self.phi2 <= 4.0:
            raise ValueError(f"constriction needs phi1 + phi2 > 4, got {self.phi1 + self.phi2:g}")
        if self.inertia_damping > 1.0:
            raise ValueError(f"inertia_damping must be in (0, 1], got {self.inertia_damping:g}")
        if self.velocity_fraction > 1.0:
            raise ValueError(f"velocity_fraction must be in (0, 1] (a fraction of each bound's range: "
                             f"above 1 a particle crosses the whole box in one step), got "
                             f"{self.velocity_fraction:g}")
        lower = np.asarray(self.lower, dtype=np.float64)
        upper = np.asarray(self.upper, dtype=np.float64)
        if lower.ndim != 1 or lower.shape != upper.shape or lower.size == 0:
            raise ValueError("lower and upper must be equal-length vectors, "
                             f"got {lower.shape} and {upper.shape}")
        if not (np.all(np.isfinite(lower)) and np.all(np.isfinite(upper))):
            raise ValueError("bounds must be finite")
        empty = np.flatnonzero(~(upper > lower))
        if empty.size:
            i = int(empty[0])
            raise ValueError(f"bound {i} is empty or inverted: lower {lower[i]:g} >= upper {upper[i]:g}")
        object.__setattr__(self, "lower", tuple(map(float, lower)))
        object.__setattr__(self, "upper", tuple(map(float, upper)))

    @property
    def dimensions(self) -> int:
        return len(self.lower)

    @property
    def chi(self) -> float:
        """Constriction coefficient χ = 2 / (φ − 2 + √(φ² − 4φ)), φ = φ1 + φ2."""
        phi = self.phi1 + self.phi2
        return 2.0 / (phi - 2.0 + math.sqrt(phi * phi - 4.0 * phi))

    @property
    def c1(self) -> float:
        return self.chi * self.phi1

    @property
    def c2(self) -> float:
        return self.chi * self.phi2

    @property
    def velocity_limit(self) -> np.ndarray:
        return self.velocity_fraction * (np.array(self.upper) - np.array(self.lower))

    def to_dict(self) -> dict:
        return {"population": self.population, "iterations": self.iterations, "phi1": self.phi1,
                "phi2": self.phi2, "chi": self.chi, "inertia_damping": self.inertia_damping,
                "velocity_fraction": self.velocity_fraction, "lower": list(self.lower),
                "upper": list(self.upper)}


@dataclass(frozen=True)
class Swarm:
    """The swarm record: arrays of shape (n_particles, dims) or (n_particles,)."""

    position: np.ndarray
    velocity: np.ndarray
    cost: np.ndarray  # cost at ``position`` (inf before the first evaluation)
    best_position: np.ndarray  # each particle's personal best
    best_cost: np.ndarray
    inertia: float

    @property
    def global_best_index(self) -> int:
        return int(np.argmin(self.best_cost))  # first minimum: deterministic ties

    @property
    def global_best_position(self) -> np.ndarray:
        return self.best_position[self.global_best_index]

    @property
    def global_best_cost(self) -> float:
        return float(self.best_cost[self.global_best_index])


def initialise(options: PSOOptions, rng: np.random.Generator) -> Swarm:
    """Positions uniform in the box, zero velocity, no costs yet; w = χ."""
    lower, upper = np.array(options.lower), np.array(options.upper)
    position = lower + rng.random((options.population, options.dimensions)) * (upper - lower)
    inf = np.full(options.population, np.inf)
    return Swarm(position, np.zeros_like(position), inf, position.copy(), inf.copy(), options.chi)


def record_costs(swarm: Swarm, cost) -> Swarm:
    """Attach the costs of the current positions and update the personal bests.

    +inf is a particle the objective rules out (``tuner.study_objective``: it diverged
    on a scenario) and never becomes a best; NaN or −inf is an error of the objective,
    not a bad particle.
    """
    cost = np.asarray(cost, dtype=np.float64)
    if cost.shape != swarm.cost.shape:
        raise ValueError(f"objective returned shape {cost.shape}, expected {swarm.cost.shape}")
    if np.any(np.isnan(cost) | (cost == -np.inf)):
        bad = np.flatnonzero(np.isnan(cost) | (cost == -np.inf))
        raise ValueError(f"objective returned NaN or -inf costs at particles {bad.tolist()}")
    improved = cost < swarm.best_cost
    return replace(swarm, cost=cost,
                   best_position=np.where(improved[:, None], swarm.position, swarm.best_position),
                   best_cost=np.where(improved, cost, swarm.best_cost))


def new_velocity(swarm: Swarm, options: PSOOptions, rng: np.random.Generator) -> np.ndarray:
    """Constriction-form velocity, clipped to ±v_max."""
    shape = swarm.position.shape
    r1, r2 = rng.random(shape), rng.random(shape)
    velocity = (swarm.inertia * swarm.velocity
                + options.c1 * r1 * (swarm.best_position - swarm.position)
                + options.c2 * r2 * (swarm.global_best_position - swarm.position))
    limit = options.velocity_limit
    return np.clip(velocity, -limit, limit)


def move(swarm: Swarm, velocity: np.ndarray, options: PSOOptions) -> Swarm:
    """x ← x + v, then clip to the box and mirror the velocity of clipped coordinates."""
    lower, upper = np.array(options.lower), np.array(options.upper)
    position = swarm.position + velocity
    outside = (position < lower) | (position > upper)
    return replace(swarm, position=np.clip(position, lower, upper),
                   velocity=np.where(outside, -velocity, velocity),
                   cost=np.full_like(swarm.cost, np.inf))


def damp_inertia(swarm: Swarm, options: PSOOptions) -> Swarm:
    return replace(swarm, inertia=swarm.inertia * options.inertia_damping)


@dataclass(frozen=True)
class Generation:
    """What the loop reports after each evaluated generation (one history row)."""

    index: int  # 1-based
    best_cost: float  # best so far
    mean_cost: float  # of this generation's evaluations
    inertia: float  # w used to move into this generation
    evaluations: int  # cumulative objective evaluations (particles)


@dataclass(frozen=True)
class PSOResult:
    best_position: np.ndarray  # (dims,)
    best_cost: float
    history: list[Generation]
    swarm: Swarm  # the final record

    @property
    def initial_best_cost(self) -> float:
        return self.history[0].best_cost

    @property
    def evaluations(self) -> int:
        return self.history[-1].evaluations


def optimise(objective: Callable[[np.ndarray], np.ndarray], options: PSOOptions,
             rng: np.random.Generator,
             callback: Callable[[Generation], None] | None = None) -> PSOResult:
    """Minimise ``objective`` over the box: the thin loop over the operators."""
    swarm = initialise(options, rng)
    history: list[Generation] = []
    for index in range(1, options.iterations + 1):
        inertia = swarm.inertia
        if index > 1:
            swarm = move(swarm, new_velocity(swarm, options, rng), options)
            swarm = damp_inertia(swarm, options)
        swarm = record_costs(swarm, objective(swarm.position.copy()))
        generation = Generation(index, swarm.global_best_cost, float(np.mean(swarm.cost)), inertia,
                                index * options.population)
        history.append(generation)
        if callback is not None:
            callback(generation)
    return PSOResult(swarm.global_best_position.copy(), swarm.global_best_cost, history, swarm)
