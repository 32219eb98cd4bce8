"""The paper's performance measures, Eqs. 30–34 (Table II), as a streaming accumulator.

Sums and maxima are accumulated one sample at a time, so the offline closed loop,
the batched tuner and the bag analysis (chunk by chunk, bounded memory) share one
implementation and agree to the last bit for the same samples.

Means are over the control samples t_k = k / rate, k = 0 … N − 1 (the integral of
Eqs. 30–31 by the rectangle rule); r = [qd, q̇d] is the desired gait, not qr.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

# Accumulator layout: [count, Σe²(6), max|e|(6), Σu²(3), max|u|(3)]
ACC_COUNT = 0
ACC_SQ_ERR = slice(1, 7)
ACC_MAX_ERR = slice(7, 13)
ACC_SQ_U = slice(13, 16)
ACC_MAX_U = slice(16, 19)
ACC_SIZE = 19

STATE_UNITS = ("m", "rad", "rad", "m/s", "rad/s", "rad/s")
EFFORT_UNITS = ("N", "N·m", "N·m")


@njit(cache=True)
def accumulate_sample(acc, x, reference, u):
    """Add one sample: state x (6,), reference [qd, q̇d, …] (≥ 6,), effort u (3,)."""
    acc[0] += 1.0
    for i in range(6):
        err = x[i] - reference[i]
        acc[1 + i] += err * err
        if abs(err) > acc[7 + i]:
            acc[7 + i] = abs(err)
    for j in range(3):
        acc[13 + j] += u[j] * u[j]
        if abs(u[j]) > acc[16 + j]:
            acc[16 + j] = abs(u[j])


@njit(cache=True)
def accumulate_chunk(acc, x, reference, u):
    """Add the samples of (n, 6), (n, ≥ 6), (n, 3) arrays in order."""
    for k in range(x.shape[0]):
        accumulate_sample(acc, x[k], reference[k], u[k])


def new_accumulator() -> np.ndarray:
    return np.zeros(ACC_SIZE)


@dataclass(frozen=True)
class TableII:
    """RMSE (6), RMSU (3) and the normalised costs of Eqs. 30–34."""

    rmse: tuple[float, ...]
    rmsu: tuple[float, ...]
    cost_e: float
    cost_u: float
    cost: float
    samples: int

    @classmethod
    def from_accumulator(cls, acc: np.ndarray) -> TableII:
        n = acc[ACC_COUNT]
        if n == 0:
            nan = float("nan")
            return cls((nan,) * 6, (nan,) * 3, nan, nan, nan, 0)
        rmse = np.sqrt(acc[ACC_SQ_ERR] / n)
        rmsu = np.sqrt(acc[ACC_SQ_U] / n)
        with np.errstate(divide="ignore", invalid="ignore"):
            cost_e = float(np.sum(np.where(acc[ACC_MAX_ERR] > 0, rmse / acc[ACC_MAX_ERR], 0.0)))
            cost_u = float(np.sum(np.where(acc[ACC_MAX_U] > 0, rmsu / acc[ACC_MAX_U], 0.0)))
        return cls(tuple(map(float, rmse)), tuple(map(float, rmsu)), cost_e, cost_u,
                   cost_e + cost_u, int(n))

    @classmethod
    def from_arrays(cls, x, reference, u) -> TableII:
        acc = new_accumulator()
        accumulate_chunk(acc, np.ascontiguousarray(x, dtype=np.float64),
                         np.ascontiguousarray(reference, dtype=np.float64),
                         np.ascontiguousarray(u, dtype=np.float64))
        return cls.from_accumulator(acc)

    def to_dict(self) -> dict:
        return {"RMSE": list(self.rmse), "RMSU": list(self.rmsu), "CostE": self.cost_e,
                "CostU": self.cost_u, "Cost": self.cost}

    def result_dict(self, diverged: bool) -> dict:
        """The keys of ``to_dict`` as a trial's result: all None (null in JSON) for a trial
        that diverged. A trial that did not run to its end has no Table II: its numbers
        over the samples before the divergence are no cost (the probe's diverged run
        showed Cost 3.0, better than a good run)."""
        if not diverged:
            return self.to_dict()
        return {"RMSE": None, "RMSU": None, "CostE": None, "CostU": None, "Cost": None}


def table_ii_lines(summary: dict) -> list[str]:
    """Table II as aligned text lines, from a dict with RMSE, RMSU, CostE, CostU, Cost (and
    ``diverged``, ``diverged_at``: a diverged trial's is one line saying it has none)."""
    if summary.get("diverged"):
        return [f"  DIVERGED at t = {summary['diverged_at']:.3f} s: no Table II, no Cost "
                "(the trial did not run to its end)"]
    lines = [f"  RMSE{i} ({unit:5s}) {value:12.5g}"
             for i, (value, unit) in enumerate(zip(summary["RMSE"], STATE_UNITS, strict=True), start=1)]
    lines += [f"  RMSU{j} ({unit:5s}) {value:12.5g}"
              for j, (value, unit) in enumerate(zip(summary["RMSU"], EFFORT_UNITS, strict=True), start=1)]
    lines += [f"  {key:13s} {summary[key]:12.4f}" for key in ("CostE", "CostU", "Cost")]
    return lines
