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

from .bounds import bounded, check_fields

_TYPO = "the paper's Eq. 8 value x 1000 fits, a typo in the exponent does not"


@dataclass(frozen=True)
class ImpedanceModel:
    """Diagonal Mr (kg | kg·m²), Br (N·s/m | N·m·s/rad), Kr (N/m | N·m/rad), paper values."""

    mass: tuple[float, float, float] = bounded(
        (10.0, 10.0, 10.0), low=0, low_open=True, high=1e4, unit="kg | kg·m²", length=3,
        why=f"target inertia Mr > 0 (Eq. 8 divides by it); paper 10; {_TYPO}")
    damping: tuple[float, float, float] = bounded(
        (10000.0, 1000.0, 1000.0), low=0, low_open=True, high=1e7, unit="N·s/m | N·m·s/rad", length=3,
        why=f"target damping Br > 0 (a passive target impedance); paper 1e4, 1e3; {_TYPO}")
    stiffness: tuple[float, float, float] = bounded(
        (500000.0, 20000.0, 20000.0), low=0, low_open=True, high=1e9, unit="N/m | N·m/rad", length=3,
        why=f"target stiffness Kr > 0 (ε returns to 0); paper 5e5, 2e4; {_TYPO}")

    def __post_init__(self) -> None:
        check_fields(self, {n: f"ImpedanceModel.{n}" for n in ("mass", "damping", "stiffness")})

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
