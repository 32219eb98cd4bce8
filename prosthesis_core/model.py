"""The 3-DOF prismatic–revolute–revolute leg: Eqs. 1–5 and 13–15 of the paper.

Every function is a compiled scalar kernel on one leg (length-3 joint vectors), so
the simulator, the controller and the batched tuner all call the same code. The
packed parameter layouts are defined in :mod:`prosthesis_core.params`.

Coordinates: q1 hip vertical displacement (m, z down), q2 thigh angle from the
forward horizontal (rad), q3 knee flexion (rad).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .params import (
    BELT_STIFFNESS,
    C2,
    C3,
    DAMPING,
    FRICTION,
    FRICTION_RATIO,
    GRAVITY,
    I2Z,
    I3Z,
    L2,
    L3,
    M1,
    M2,
    M3,
    STANDOFF,
)

N_JOINTS = 3
N_PARAMS = 8


@njit(cache=True)
def parameter_vector(leg, out):
    """p of Eq. 14 (r = 8) from the packed leg parameters."""
    m1, m2, m3 = leg[M1], leg[M2], leg[M3]
    l2, c2, c3 = leg[L2], leg[C2], leg[C3]
    out[0] = m1 + m2 + m3
    out[1] = m3 * l2 + m2 * l2 + m2 * c2
    out[2] = m3 * c3
    out[3] = (leg[I2Z] + leg[I3Z] + m2 * c2 * c2 + m3 * c3 * c3
              + m2 * l2 * l2 + m3 * l2 * l2 + 2.0 * m2 * c2 * l2)
    out[4] = m3 * c3 * l2
    out[5] = m3 * c3 * c3 + leg[I3Z]
    out[6] = leg[DAMPING]
    out[7] = leg[FRICTION]


@njit(cache=True)
def regressor(q, dq, v, dv, gravity, out):
    """Acceleration-free regressor Y(q, q̇, v, v̇) of Eq. 15, written into out (3, 8).

    Y p = M v̇ + C v + g + R (Eq. 13).
    """
    c2, s2 = math.cos(q[1]), math.sin(q[1])
    c3, s3 = math.cos(q[2]), math.sin(q[2])
    c23, s23 = math.cos(q[1] + q[2]), math.sin(q[1] + q[2])
    a = dv[0] - gravity
    out[:, :] = 0.0
    out[0, 0] = a
    out[0, 1] = dv[1] * c2 - v[1] * dq[1] * s2
    out[0, 2] = ((dv[1] + dv[2]) * c23
                 - (v[1] * dq[2] + v[1] * dq[1] + v[2] * dq[1] + v[2] * dq[2]) * s23)
    out[0, 7] = np.sign(dq[0])
    out[1, 1] = a * c2
    out[1, 2] = a * c23
    out[1, 3] = dv[1]
    out[1, 4] = (2.0 * dv[1] + dv[2]) * c3 - (v[1] * dq[2] + v[2] * dq[2] + v[2] * dq[1]) * s3
    out[1, 5] = dv[2]
    out[1, 6] = dq[1]
    out[2, 2] = a * c23
    out[2, 4] = dv[1] * c3 + v[1] * dq[1] * s3
    out[2, 5] = dv[1] + dv[2]


# Each term of Eq. 1 is written once, as a scalar kernel on the joint angles'
# sines and cosines (``joint_trig``); the array functions below fill matrices from
# them for tests, the controller and analysis, and the plant's derivative
# (plant.plant_derivative) combines them without temporaries: one set of formulas,
# six trigonometric calls per evaluation instead of fourteen.


@njit(cache=True, inline="always")
def joint_trig(q):
    """(cos q2, sin q2, cos q3, sin q3, cos(q2+q3), sin(q2+q3))."""
    return (math.cos(q[1]), math.sin(q[1]), math.cos(q[2]), math.sin(q[2]),
            math.cos(q[1] + q[2]), math.sin(q[1] + q[2]))


@njit(cache=True, inline="always")
def mass_entries(p, c2, c3, c23):
    """Upper triangle (m00, m01, m02, m11, m12, m22) of M(q), consistent with Eq. 15."""
    m01 = p[1] * c2 + p[2] * c23
    return p[0], m01, p[2] * c23, p[3] + 2.0 * p[4] * c3, p[5] + p[4] * c3, p[5]


@njit(cache=True, inline="always")
def coriolis_entries(dq, p, s2, s3, s23):
    """Non-zero entries (c01, c02, c11, c12, c21) of C(q, q̇), Ṁ − 2C skew-symmetric."""
    c02 = -p[2] * (dq[1] + dq[2]) * s23
    return (-p[1] * dq[1] * s2 + c02, c02, -p[4] * dq[2] * s3,
            -p[4] * (dq[1] + dq[2]) * s3, p[4] * dq[1] * s3)


@njit(cache=True, inline="always")
def gravity_entries(p, gravity, c2, c23):
    """g(q): gravity enters as −g on the z-down hip axis."""
    return -p[0] * gravity, -(p[1] * c2 + p[2] * c23) * gravity, -p[2] * c23 * gravity


@njit(cache=True, inline="always")
def friction_entries(dq, p):
    """R(q̇): Coulomb friction on the hip slide, viscous damping at the thigh."""
    return p[7] * np.sign(dq[0]), p[6] * dq[1], 0.0


@njit(cache=True, inline="always")
def foot_depth_entries(q1, s2, s23, l2, l3):
    """Lz of Eq. 2: vertical position of the sole, z down from the hip origin."""
    return q1 + l2 * s2 + l3 * s23


@njit(cache=True, inline="always")
def ground_reaction_entries(q1, s2, s23, leg, treadmill):
    """(Fx, Fz) of Eqs. 2–4: belt spring below the standoff, zero above."""
    depth = foot_depth_entries(q1, s2, s23, leg[L2], leg[L3]) - treadmill[STANDOFF]
    fz = treadmill[BELT_STIFFNESS] * depth if depth > 0.0 else 0.0
    return treadmill[FRICTION_RATIO] * fz, fz


@njit(cache=True, inline="always")
def grf_torque_entries(fx, fz, l2, l3, c2, s2, c23, s23):
    """Te of Eq. 5: the GRF mapped to joint space, Te = Jᵀ [Fx, Fz] of the sole."""
    return (fz, fz * (l2 * c2 + l3 * c23) - fx * (l2 * s2 + l3 * s23),
            fz * l3 * c23 - fx * l3 * s23)


@njit(cache=True, inline="always")
def solve_spd3_entries(a00, a10, a20, a11, a21, a22, b0, b1, b2):
    """x of a x = b for a symmetric positive definite 3×3 a (Cholesky).

    A matrix that is not positive definite gives NaN, which the callers treat as
    divergence.
    """
    l00 = math.sqrt(a00)
    l10 = a10 / l00
    l20 = a20 / l00
    l11 = math.sqrt(a11 - l10 * l10)
    l21 = (a21 - l20 * l10) / l11
    l22 = math.sqrt(a22 - l20 * l20 - l21 * l21)
    y0 = b0 / l00
    y1 = (b1 - l10 * y0) / l11
    y2 = (b2 - l20 * y0 - l21 * y1) / l22
    x2 = y2 / l22
    x1 = (y1 - l21 * x2) / l11
    return (y0 - l10 * x1 - l20 * x2) / l00, x1, x2


@njit(cache=True)
def mass_matrix(q, p, out):
    """M(q) consistent with Eq. 15 (see docs/equations.md), written into out (3, 3)."""
    c2, _, c3, _, c23, _ = joint_trig(q)
    m00, m01, m02, m11, m12, m22 = mass_entries(p, c2, c3, c23)
    out[0, 0] = m00
    out[0, 1] = out[1, 0] = m01
    out[0, 2] = out[2, 0] = m02
    out[1, 1] = m11
    out[1, 2] = out[2, 1] = m12
    out[2, 2] = m22


@njit(cache=True)
def coriolis_matrix(q, dq, p, out):
    """C(q, q̇) consistent with Eq. 15, with Ṁ − 2C skew-symmetric; into out (3, 3)."""
    _, s2, _, s3, _, s23 = joint_trig(q)
    out[:, :] = 0.0
    out[0, 1], out[0, 2], out[1, 1], out[1, 2], out[2, 1] = coriolis_entries(dq, p, s2, s3, s23)


@njit(cache=True)
def gravity_vector(q, p, gravity, out):
    """g(q) into out (3,)."""
    c2, _, _, _, c23, _ = joint_trig(q)
    out[0], out[1], out[2] = gravity_entries(p, gravity, c2, c23)


@njit(cache=True)
def friction_vector(dq, p, out):
    """R(q̇) into out (3,)."""
    out[0], out[1], out[2] = friction_entries(dq, p)


@njit(cache=True)
def potential_energy(q, p, gravity):
    """V(q) with ∂V/∂q = g(q); used to check energy conservation."""
    return -gravity * (p[0] * q[0] + p[1] * math.sin(q[1]) + p[2] * math.sin(q[1] + q[2]))


@njit(cache=True)
def foot_depth(q, l2, l3):
    """Lz of Eq. 2 at q."""
    return foot_depth_entries(q[0], math.sin(q[1]), math.sin(q[1] + q[2]), l2, l3)


@njit(cache=True)
def ground_reaction(q, leg, treadmill, out):
    """(Fx, Fz) of Eqs. 3–4 into out (2,)."""
    out[0], out[1] = ground_reaction_entries(q[0], math.sin(q[1]), math.sin(q[1] + q[2]),
                                             leg, treadmill)


@njit(cache=True)
def grf_joint_torque(q, fx, fz, l2, l3, out):
    """Te of Eq. 5 into out (3,)."""
    c2, s2, _, _, c23, s23 = joint_trig(q)
    out[0], out[1], out[2] = grf_torque_entries(fx, fz, l2, l3, c2, s2, c23, s23)


@njit(cache=True)
def solve_spd3(a, b, out):
    """Solve a x = b for a symmetric positive definite 3×3 a into out (3,)."""
    out[0], out[1], out[2] = solve_spd3_entries(a[0, 0], a[1, 0], a[2, 0], a[1, 1], a[2, 1],
                                                a[2, 2], b[0], b[1], b[2])


def matrices(q, dq, leg):
    """M, C, g, R at one state, as new numpy arrays (for tests and analysis)."""
    p = np.empty(N_PARAMS)
    parameter_vector(leg, p)
    m, c = np.empty((3, 3)), np.empty((3, 3))
    g, r = np.empty(3), np.empty(3)
    q, dq = np.asarray(q, dtype=np.float64), np.asarray(dq, dtype=np.float64)
    mass_matrix(q, p, m)
    coriolis_matrix(q, dq, p, c)
    gravity_vector(q, p, leg[GRAVITY], g)
    friction_vector(dq, p, r)
    return m, c, g, r
