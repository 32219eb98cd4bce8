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

from .bounds import bounded, check_fields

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


# The ranges (prosthesis_core.bounds): each quantity > 0 (friction and damping >= 0) and at
# most a round number well beyond Table I that leaves room for the robustness study's scale
# factors (up to 10x, bounds.SCALE) but not for a unit slip: a mass in g instead of kg,
# a length in mm instead of m lands outside (x1000).
_SLIP = "Table I x 10 fits, a unit slip (g for kg, mm for m) does not"


@dataclass(frozen=True)
class LegParams:
    """Table I of the paper: masses kg, lengths m, f N, b N·m·s, inertias kg·m², g m/s²."""

    m1: float = bounded(40.5969, low=0, low_open=True, high=1000, unit="kg",
                        why=f"link 1, the hip carriage (Table I 40.6 kg); {_SLIP}")
    m2: float = bounded(8.5731, low=0, low_open=True, high=200, unit="kg",
                        why=f"the thigh (Table I 8.57 kg); {_SLIP}")
    m3: float = bounded(2.29, low=0, low_open=True, high=200, unit="kg",
                        why=f"shank and foot (Table I 2.29 kg); {_SLIP}")
    l2: float = bounded(0.425, low=0, low_open=True, high=10, unit="m",
                        why=f"thigh length (Table I 0.425 m); {_SLIP}")
    l3: float = bounded(0.527, low=0, low_open=True, high=10, unit="m",
                        why=f"knee to sole (Table I 0.527 m); {_SLIP}")
    c2: float = bounded(0.09, low=0, low_open=True, high=10, unit="m",
                        why=f"thigh centre of mass beyond l2 (docs/equations.md reading, 0.09 m); {_SLIP}")
    c3: float = bounded(0.32, low=0, low_open=True, high=10, unit="m",
                        why=f"shank centre of mass from the knee (0.32 m); {_SLIP}")
    f: float = bounded(83.33, low=0, high=10000, unit="N",
                       why="sliding friction on link 1 (Table I 83.3 N); >= 0: friction takes energy")
    b: float = bounded(9.75, low=0, high=1000, unit="N·m·s",
                       why="rotary damping at the thigh (Table I 9.75 N·m·s); >= 0: damping takes energy")
    I2z: float = bounded(0.138, low=0, low_open=True, high=50, unit="kg·m²",
                         why=f"thigh inertia (Table I 0.138 kg·m²); {_SLIP}")
    I3z: float = bounded(0.0618, low=0, low_open=True, high=50, unit="kg·m²",
                         why=f"shank inertia (Table I 0.0618 kg·m²); {_SLIP}")
    g: float = bounded(9.81, low=0, low_open=True, high=100, unit="m/s²",
                       why="gravity (9.81 m/s²); cm/s² lands outside")

    def __post_init__(self) -> None:
        check_fields(self)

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

    s_z: float = bounded(0.905, low=0, low_open=True, high=500, unit="m",
                         why="hip origin to belt, z down (0.905 m); a belt out of the leg's reach "
                             "(free flight) fits, 905 (mm for m) does not")
    k_b: float = bounded(37000.0, low=1000, high=1e7, unit="N/m",
                         why="belt stiffness (37 kN/m): softer than 1 kN/m, the carriage's weight "
                             "(~500 N) sinks the foot beyond the hip's 0.5 m travel; 270x the "
                             "paper's at most")
    beta: float = bounded(0.2, low=0, high=2, unit="",
                          why="belt friction ratio Fx = beta Fz (0.2); above 2 no belt and sole "
                              "grip that hard (rubber on rubber is about 1)")

    def __post_init__(self) -> None:
        check_fields(self)

    def as_array(self) -> np.ndarray:
        return np.array([getattr(self, n) for n in TREADMILL_FIELDS], dtype=np.float64)

    @classmethod
    def from_mapping(cls, values: dict) -> TreadmillParams:
        unknown = set(values) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown treadmill parameter(s): {sorted(unknown)}")
        return cls(**{k: _from_text("TreadmillParams", k, v) for k, v in values.items()})


PAPER_X0 = (0.019, 1.13, 0.09, 0.09, 0.0, 1.6)  # the paper's initial state, Simulation Results
