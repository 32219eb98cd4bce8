"""Target impedance model, Eq. 8: Mr (q̈r − q̈d) + Br (q̇r − q̇d) + Kr (qr − qd) = −Te.

Written in the deviation ε = qr − qd, Eq. 8 is linear and time-invariant,
Mr ε̈ + Br ε̇ + Kr ε = −Te, whatever qd does. With T̂e held over a control period
it is discretised exactly (matrix exponential of the augmented system), so the
−947 rad/s hip pole is integrated without error at 1 kHz, and qr = qd + ε is
exact at every sample of the desired trajectory: no staircase in qd.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _vector3(owner: str, name: str, values) -> tuple[float, float, float]:
    arr = np.asarray(values, dtype=np.float64)
    if arr.shape != (3,):
        raise ValueError(f"{owner}.{name} must have 3 entries (hip, thigh, knee), got {values!r}")
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ValueError(f"{owner}.{name} must be finite and > 0, got {values!r}")
    return tuple(float(v) for v in arr)  # type: ignore[return-value]


@dataclass(frozen=True)
class ImpedanceModel:
    """Diagonal Mr (kg | kg·m²), Br (N·s/m | N·m·s/rad), Kr (N/m | N·m/rad), paper values."""

    mass: tuple[float, float, float] = (10.0, 10.0, 10.0)
    damping: tuple[float, float, float] = (10000.0, 1000.0, 1000.0)
    stiffness: tuple[float, float, float] = (500000.0, 20000.0, 20000.0)

    def __post_init__(self) -> None:
        for name in ("mass", "damping", "stiffness"):
            object.__setattr__(self, name, _vector3("ImpedanceModel", name, getattr(self, name)))

    def poles(self) -> np.ndarray:
        """Roots of Mr s² + Br s + Kr per joint, shape (3, 2)."""
        return np.array([np.sort(np.roots([m, b, k]))
                         for m, b, k in zip(self.mass, self.damping, self.stiffness, strict=True)])

    def discretise(self, period_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Exact zero-order-hold map [ε, ε̇]ₖ₊₁ = Φ [ε, ε̇]ₖ + Γ T̂eₖ per joint.

        Returns Φ of shape (3, 2, 2) and Γ of shape (3, 2).
        """
        phi = np.empty((3, 2, 2))
        gamma = np.empty((3, 2))
        for j, (m, b, k) in enumerate(zip(self.mass, self.damping, self.stiffness, strict=True)):
            augmented = np.array([[0.0, 1.0, 0.0],
                                  [-k / m, -b / m, -1.0 / m],
                                  [0.0, 0.0, 0.0]]) * period_s
            e = expm(augmented)
            phi[j] = e[:2, :2]
            gamma[j] = e[:2, 2]
        return phi, gamma


def expm(a: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring of a degree-20 Taylor series.

    Enough for the small, real-eigenvalue matrices here (relative error ~1e-15).
    """
    norm = np.linalg.norm(a, ord=1)
    squarings = max(0, int(np.ceil(np.log2(norm / 0.25))) if norm > 0 else 0)
    scaled = a / 2.0**squarings
    result = np.eye(a.shape[0])
    term = np.eye(a.shape[0])
    for n in range(1, 21):
        term = term @ scaled / n
        result = result + term
    for _ in range(squarings):
        result = result @ result
    return result
