"""Physical parameters of the test robot and the treadmill (paper Table I).

Frozen dataclasses that validate on construction; ``as_array`` packs them in the
fixed layouts that the compiled kernels in :mod:`prosthesis_core.model` read.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, fields

import numpy as np

# Layout of the packed leg-parameter array read by the kernels.
LEG_FIELDS = ("m1", "m2", "m3", "l2", "l3", "c2", "c3", "f", "b", "I2z", "I3z", "g")
M1, M2, M3, L2, L3, C2, C3, FRICTION, DAMPING, I2Z, I3Z, GRAVITY = range(len(LEG_FIELDS))

# Parameters the controller does not know, scaled in the robustness study (docs/equations.md).
UNCERTAIN_FIELDS = ("m1", "m2", "m3", "c2", "c3", "I2z", "I3z", "f", "b")
GEOMETRY_FIELDS = ("l2", "l3")
FACTOR_FIELDS = UNCERTAIN_FIELDS + GEOMETRY_FIELDS  # what LegParams.with_factors may scale

TREADMILL_FIELDS = ("s_z", "k_b", "beta")
STANDOFF, BELT_STIFFNESS, FRICTION_RATIO = range(len(TREADMILL_FIELDS))


def _require_finite(owner: str, name: str, value: float, *, positive: bool) -> None:
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        raise TypeError(f"{owner}.{name} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"{owner}.{name} must be finite, got {value!r}")
    if positive and value <= 0:
        raise ValueError(f"{owner}.{name} must be > 0, got {value!r}")
    if not positive and value < 0:
        raise ValueError(f"{owner}.{name} must be >= 0, got {value!r}")


def _from_text(owner: str, name: str, value):
    """A mapping's value as a float; an error names the field (bools pass to validation)."""
    if isinstance(value, bool):
        return value
    try:
        return float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{owner}.{name} must be a number, got {value!r}") from None


@dataclass(frozen=True)
class LegParams:
    """Table I of the paper: masses kg, lengths m, f N, b N·m·s, inertias kg·m², g m/s²."""

    m1: float = 40.5969  # kg, link 1 (hip carriage)
    m2: float = 8.5731  # kg, thigh
    m3: float = 2.29  # kg, shank and foot
    l2: float = 0.425  # m, thigh length
    l3: float = 0.527  # m, knee to sole
    c2: float = 0.09  # m, thigh centre of mass beyond l2 (docs/equations.md reading)
    c3: float = 0.32  # m, shank centre of mass from the knee
    f: float = 83.33  # N, sliding friction on link 1
    b: float = 9.75  # N·m·s, rotary damping at the thigh
    I2z: float = 0.138  # kg·m²
    I3z: float = 0.0618  # kg·m²
    g: float = 9.81  # m/s²

    def __post_init__(self) -> None:
        for name in LEG_FIELDS:
            _require_finite("LegParams", name, getattr(self, name),
                            positive=name not in ("f", "b"))

    def scaled(self, factor: float, *, geometry: bool = False) -> LegParams:
        """The robustness study's plant: uncertain parameters times ``factor``.

        Geometry (l2, l3) is scaled only when asked (docs/equations.md reading).
        """
        _require_finite("scale", "factor", factor, positive=True)
        names = UNCERTAIN_FIELDS + (GEOMETRY_FIELDS if geometry else ())
        return self.with_factors({n: factor for n in names})

    def with_factors(self, factors: Mapping[str, float]) -> LegParams:
        """Each named parameter times its own factor (a subject's leg is no scaled copy).

        Names from ``FACTOR_FIELDS``; every factor finite and > 0. ``scaled(k)`` is the
        special case of one factor k on every uncertain parameter.
        """
        unknown = sorted(set(factors) - set(FACTOR_FIELDS))
        if unknown:
            raise ValueError(f"no factor for {unknown}: factors apply to {', '.join(FACTOR_FIELDS)}")
        for name, factor in factors.items():
            _require_finite("factor", name, factor, positive=True)
        return dataclasses.replace(self, **{n: getattr(self, n) * k for n, k in factors.items()})

    def as_array(self) -> np.ndarray:
        return np.array([getattr(self, n) for n in LEG_FIELDS], dtype=np.float64)

    @classmethod
    def from_mapping(cls, values: dict) -> LegParams:
        unknown = set(values) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown leg parameter(s): {sorted(unknown)}")
        return cls(**{k: _from_text("LegParams", k, v) for k, v in values.items()})


@dataclass(frozen=True)
class TreadmillParams:
    """Belt contact model of Eqs. 2–4: standoff m, belt stiffness N/m, friction ratio."""

    s_z: float = 0.905  # m, hip origin to belt (z down)
    k_b: float = 37000.0  # N/m
    beta: float = 0.2  # Fx = beta * Fz

    def __post_init__(self) -> None:
        for name in TREADMILL_FIELDS:
            _require_finite("TreadmillParams", name, getattr(self, name),
                            positive=name != "beta")

    def as_array(self) -> np.ndarray:
        return np.array([getattr(self, n) for n in TREADMILL_FIELDS], dtype=np.float64)

    @classmethod
    def from_mapping(cls, values: dict) -> TreadmillParams:
        unknown = set(values) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown treadmill parameter(s): {sorted(unknown)}")
        return cls(**{k: _from_text("TreadmillParams", k, v) for k, v in values.items()})


PAPER_X0 = (0.019, 1.13, 0.09, 0.09, 0.0, 1.6)  # the paper's initial state, Simulation Results
