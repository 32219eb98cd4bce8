"""Desired gait qd(t): one function of time, with continuous q̇d and q̈d, for every consumer.

The offline loop (``GaitReference.grid``), the reference node, the sim and the rig
emulator (``GaitReference.sample``) all evaluate the same compiled kernel, so a lockstep
run and ``tuner evaluate`` see the same reference bit for bit. Two representations:

* ``SampledGait``, a file followed as given: piecewise quintic Hermite through the file's
  samples, C2 across them, equal to the file at every sample time. Where the file gives
  (q, q̇, q̈) they are the knots' values; with (q, q̇), q̈ at the knots is the derivative of
  a C2 cubic spline through q̇; with q alone, the C2 cubic spline through q (not-a-knot
  ends), which the quintic reproduces exactly.
* ``FourierGait``, a loop: a Fourier series fitted by least squares over whole loops, so
  the gait repeats seamlessly and its derivatives are exact. The bundled CSU gait is one
  (``csu_gait``), and so is a user's file that is looped.

A user's file (``load_gait``, rules of the file itself in ``gait_file``):

* covering the run (its span reaches the trial's last control sample): followed as given;
* with a gait period (``--gait-period S``, a recording of whole strides): looped at S;
* shorter than the run, without a period: taken as one loop (period = span + one median
  step); refused when its end does not join its start (``JUMP_TOLERANCE``). A loop's
  harmonic count is every harmonic the samples resolve (below their Nyquist rate) up to
  ``LOOP_BAND_HZ``; its fit residual against the file must stay within
  ``RESIDUAL_TOLERANCE`` RMS, or the file is refused with the residual per joint.

Every reference carries a ``GaitProvenance`` (file, samples, span, looped, period,
interpolation, residual against the file's own samples) that each trial prints.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from numba import njit

from .bounds import Bound
from .gait_file import (  # noqa: F401 (GaitFileError and the columns are part of this API)
    ACCELERATION_COLUMNS,
    POSITION_COLUMNS,
    VELOCITY_COLUMNS,
    GaitFileError,
    GaitSamples,
    read_gait_csv,
)
from .plant import sample_time

CSU_NAME = "gait/gtk_leg2d_rawdata.txt"  # in data/gait, or an installed copy (prosthesis_core.data_files)
CSU_HARMONICS = 8  # ≈ 6.7 Hz at the 1.195 s stride, the leg2d.m 6 Hz filter's band
HEEL_STRIKE_THRESHOLD_N = 50.0

# A looped user file: harmonics up to this frequency (walking kinematics lie below ~7–10 Hz;
# the band keeps twice that, and what lies above it in a file is noise or a seam).
LOOP_BAND_HZ = 20.0
MIN_LOOP_PERIOD_S = 0.2  # no stride is shorter
RESIDUAL_TOLERANCE = (1e-3, 2e-3, 2e-3)  # m, rad, rad: RMS of the loop fit against the file
# The seam of a loop, last sample to first: position (m, rad, rad) and, where the file gives
# dq, velocity (m/s, rad/s): the position tolerance times 2π · 8 Hz, the gait's band.
JUMP_TOLERANCE = (1e-3, 2e-3, 2e-3)
VELOCITY_JUMP_TOLERANCE = (0.05, 0.1, 0.1)
MAX_FIT_ELEMENTS = 25_000_000  # rows × columns of a loop's least-squares system (200 MB)
TIME_SLACK_S = 1e-9  # a sample this close past a file's last row still lies on it
GAIT_PERIOD_S = Bound(0.0, 3600.0, "s", "0: the gait file decides (followed as given, or one loop); else "
                      f"loop the file at this stride period, from {MIN_LOOP_PERIOD_S:g} s (no stride is "
                      "shorter) to the file's span")


# --- the kernels: one evaluation for every consumer ---------------------------------------

@njit(cache=True)
def fourier_sample(cos_coeffs, sin_coeffs, omega, t, out):
    """[qd, q̇d, q̈d] at time t into out (9,); coefficients are (3, H + 1)."""
    for j in range(3):
        q = cos_coeffs[j, 0]
        dq = 0.0
        ddq = 0.0
        for n in range(1, cos_coeffs.shape[1]):
            w = n * omega
            c = math.cos(w * t)
            s = math.sin(w * t)
            a = cos_coeffs[j, n]
            b = sin_coeffs[j, n]
            q += a * c + b * s
            dq += w * (b * c - a * s)
            ddq -= w * w * (a * c + b * s)
        out[j] = q
        out[3 + j] = dq
        out[6 + j] = ddq


@njit(cache=True)
def fourier_grid(cos_coeffs, sin_coeffs, omega, n_samples, rate_hz, out):
    """The reference at every control sample t_k = k / rate_hz, into out (n, 9)."""
    for k in range(n_samples):
        fourier_sample(cos_coeffs, sin_coeffs, omega, k / rate_hz, out[k])


@njit(cache=True)
def fourier_times(cos_coeffs, sin_coeffs, omega, times, out):
    """``fourier_sample`` at each of ``times``, into out (n, 9)."""
    for k in range(times.shape[0]):
        fourier_sample(cos_coeffs, sin_coeffs, omega, times[k], out[k])


@njit(cache=True)
def hermite_sample(knots, coeffs, t, out):
    """[qd, q̇d, q̈d] at time t into out (9,) from the piecewise polynomial of ``SampledGait``:
    on [knots[i], knots[i+1]], q_j = Σ_p coeffs[i, j, p] τ^p with τ = t − knots[i]."""
    i = np.searchsorted(knots, t, side="right") - 1
    i = min(max(i, 0), knots.shape[0] - 2)
    tau = t - knots[i]
    for j in range(3):
        c = coeffs[i, j]
        out[j] = c[0] + tau * (c[1] + tau * (c[2] + tau * (c[3] + tau * (c[4] + tau * c[5]))))
        out[3 + j] = c[1] + tau * (2.0 * c[2] + tau * (3.0 * c[3] + tau * (4.0 * c[4] + tau * 5.0 * c[5])))
        out[6 + j] = 2.0 * c[2] + tau * (6.0 * c[3] + tau * (12.0 * c[4] + tau * 20.0 * c[5]))


@njit(cache=True)
def hermite_grid(knots, coeffs, n_samples, rate_hz, out):
    """``hermite_sample`` at every control sample t_k = k / rate_hz, into out (n, 9)."""
    for k in range(n_samples):
        hermite_sample(knots, coeffs, k / rate_hz, out[k])


@njit(cache=True)
def hermite_times(knots, coeffs, times, out):
    """``hermite_sample`` at each of ``times``, into out (n, 9)."""
    for k in range(times.shape[0]):
        hermite_sample(knots, coeffs, times[k], out[k])


@njit(cache=True)
def spline_slopes(t, y):
    """Knot slopes of the C2 cubic spline through (t, y) with not-a-knot ends (n ≥ 4).

    The tridiagonal system for the slopes (continuity of y'' at the interior knots, y'''
    at the second and second-last) solved by elimination without pivoting: every interior
    row is diagonally dominant.
    """
    n = t.shape[0]
    h = np.diff(t)
    d = np.diff(y) / h
    lower = np.zeros(n)
    diag = np.zeros(n)
    upper = np.zeros(n)
    rhs = np.zeros(n)
    diag[0] = h[1]
    upper[0] = h[0] + h[1]
    rhs[0] = ((h[0] + 2.0 * (h[0] + h[1])) * h[1] * d[0] + h[0] * h[0] * d[1]) / (h[0] + h[1])
    for i in range(1, n - 1):
        lower[i] = h[i]
        diag[i] = 2.0 * (h[i - 1] + h[i])
        upper[i] = h[i - 1]
        rhs[i] = 3.0 * (h[i] * d[i - 1] + h[i - 1] * d[i])
    a, b = h[n - 2], h[n - 3]
    lower[n - 1] = a + b
    diag[n - 1] = b
    rhs[n - 1] = (a * a * d[n - 3] + (2.0 * (a + b) + a) * b * d[n - 2]) / (a + b)
    for i in range(1, n):
        f = lower[i] / diag[i - 1]
        diag[i] -= f * upper[i - 1]
        rhs[i] -= f * rhs[i - 1]
    m = np.empty(n)
    m[n - 1] = rhs[n - 1] / diag[n - 1]
    for i in range(n - 2, -1, -1):
        m[i] = (rhs[i] - upper[i] * m[i + 1]) / diag[i]
    return m


# --- where a reference came from --------------------------------------------------------------

def _length(value: float, joint: int) -> str:
    """A position or position error of joint ``joint`` in mm or mrad."""
    return f"{value * 1e3:.3g} {'mm' if joint == 0 else 'mrad'}"


@dataclass(frozen=True)
class GaitProvenance:
    """Where a reference came from and how faithful it is to its samples."""

    file: str
    samples: int
    span_s: float  # first to last sample
    sample_rate_hz: float  # 1 / median time step
    columns: str  # "q", "q, dq" or "q, dq, ddq"
    looped: bool
    period_s: float | None  # the loop's period; None when followed as given
    why: str  # why followed as given or looped
    interpolation: str
    harmonics: int | None
    residual_rms: tuple[float, float, float]  # reference − the file's q at its sample times (m, rad, rad)
    residual_max: tuple[float, float, float]

    def to_dict(self) -> dict:
        return {"file": self.file, "samples": self.samples, "span_s": self.span_s,
                "sample_rate_hz": self.sample_rate_hz, "columns": self.columns, "looped": self.looped,
                "period_s": self.period_s, "why": self.why, "interpolation": self.interpolation,
                "harmonics": self.harmonics, "residual_rms": list(self.residual_rms),
                "residual_max": list(self.residual_max)}

    def describe(self) -> str:
        """One line: what is followed, how, and how closely."""
        how = (f"looped, period {self.period_s:.6g} s ({self.why})" if self.looped
               else f"followed as given ({self.why})")
        rms = ", ".join(_length(v, j) for j, v in enumerate(self.residual_rms))
        worst = ", ".join(_length(v, j) for j, v in enumerate(self.residual_max))
        return (f"{self.file}: {self.samples} samples over {self.span_s:.6g} s "
                f"({self.sample_rate_hz:.6g} Hz; {self.columns}), {how}; {self.interpolation}; "
                f"residual at the file's samples RMS {rms}, max {worst}")


def _residuals(reference: GaitReference, t: np.ndarray, q: np.ndarray):
    error = reference.at(t)[:, :3] - q
    rms = tuple(float(v) for v in np.sqrt(np.mean(error**2, axis=0)))
    worst = tuple(float(v) for v in np.max(np.abs(error), axis=0))
    return rms, worst


# --- the reference ------------------------------------------------------------------------------

class GaitReference:
    """qd(t) with q̇d, q̈d: ``sample(t)`` and ``grid(n, rate)`` evaluate the same kernel."""

    provenance: GaitProvenance

    @property
    def source(self) -> str:
        return self.provenance.file

    @property
    def fit_rms(self) -> tuple[float, float, float]:
        return self.provenance.residual_rms

    @property
    def end_s(self) -> float:
        """The last time the reference is defined (inf for a loop)."""
        return math.inf

    def last_sample(self, rate_hz: float) -> int | None:
        """Index of the last control sample inside the reference (None for a loop)."""
        if math.isinf(self.end_s):
            return None
        k = int(math.floor(self.end_s * rate_hz))
        while sample_time(k + 1, rate_hz) <= self.end_s + TIME_SLACK_S:
            k += 1
        while sample_time(k, rate_hz) > self.end_s + TIME_SLACK_S:
            k -= 1
        return k

    def _check_time(self, t: float) -> None:
        if not (-TIME_SLACK_S <= t <= self.end_s + TIME_SLACK_S) and not math.isinf(self.end_s):
            raise ValueError(f"t = {t!r} s lies outside the gait file's samples "
                             f"[0, {self.end_s!r}] s ({self.source})")

    def sample(self, t: float) -> np.ndarray:
        """[qd(3), q̇d(3), q̈d(3)] at time t (s)."""
        out = np.empty(9)
        self._check_time(float(t))
        self._sample_into(float(t), out)
        return out

    def grid(self, n_samples: int, rate_hz: float) -> np.ndarray:
        """The reference at samples k / rate_hz, k = 0 … n − 1, shape (n, 9)."""
        out = np.empty((n_samples, 9))
        if n_samples:
            self._check_time((n_samples - 1) / rate_hz)
        self._grid_into(n_samples, float(rate_hz), out)
        return out

    def at(self, times) -> np.ndarray:
        """The reference at each of ``times`` (s), shape (n, 9)."""
        times = np.ascontiguousarray(times, dtype=np.float64)
        out = np.empty((len(times), 9))
        if len(times):
            self._check_time(float(times.min()))
            self._check_time(float(times.max()))
        self._times_into(times, out)
        return out

    def _sample_into(self, t: float, out: np.ndarray) -> None:
        raise NotImplementedError

    def _grid_into(self, n_samples: int, rate_hz: float, out: np.ndarray) -> None:
        raise NotImplementedError

    def _times_into(self, times: np.ndarray, out: np.ndarray) -> None:
        raise NotImplementedError


@dataclass(frozen=True)
class FourierGait(GaitReference):
    """A periodic desired trajectory: Fourier coefficients over one period."""

    period_s: float
    cos_coeffs: np.ndarray  # (3, H + 1); column 0 is the mean
    sin_coeffs: np.ndarray  # (3, H + 1); column 0 unused (zero)
    provenance: GaitProvenance

    @property
    def harmonics(self) -> int:
        return self.cos_coeffs.shape[1] - 1

    @property
    def omega(self) -> float:
        return 2.0 * math.pi / self.period_s

    def _sample_into(self, t: float, out: np.ndarray) -> None:
        fourier_sample(self.cos_coeffs, self.sin_coeffs, self.omega, t, out)

    def _grid_into(self, n_samples: int, rate_hz: float, out: np.ndarray) -> None:
        fourier_grid(self.cos_coeffs, self.sin_coeffs, self.omega, n_samples, rate_hz, out)

    def _times_into(self, times: np.ndarray, out: np.ndarray) -> None:
        fourier_times(self.cos_coeffs, self.sin_coeffs, self.omega, times, out)


@dataclass(frozen=True)
class SampledGait(GaitReference):
    """A file followed as given: piecewise quintic polynomials between its samples."""

    knots: np.ndarray  # (n,) s, the file's sample times from its first
    coeffs: np.ndarray  # (n − 1, 3, 6) polynomial coefficients in τ = t − knots[i]
    provenance: GaitProvenance

    period_s = None

    @property
    def end_s(self) -> float:
        return float(self.knots[-1])

    def _sample_into(self, t: float, out: np.ndarray) -> None:
        hermite_sample(self.knots, self.coeffs, t, out)

    def _grid_into(self, n_samples: int, rate_hz: float, out: np.ndarray) -> None:
        hermite_grid(self.knots, self.coeffs, n_samples, rate_hz, out)

    def _times_into(self, times: np.ndarray, out: np.ndarray) -> None:
        hermite_times(self.knots, self.coeffs, times, out)


# --- building the references ------------------------------------------------------------------

def quintic_hermite(t, q, dq, ddq) -> np.ndarray:
    """Coefficients (n − 1, 3, 6) of the quintic on each interval matching (q, q̇, q̈) at both ends."""
    h = np.diff(t)[:, None]
    q0, q1, v0, v1, a0, a1 = q[:-1], q[1:], dq[:-1], dq[1:], ddq[:-1], ddq[1:]
    d = q1 - q0 - v0 * h - 0.5 * a0 * h * h  # what the quadratic from the left end misses
    e = v1 - v0 - a0 * h
    f = a1 - a0
    coeffs = np.empty((len(h), 3, 6))
    coeffs[..., 0] = q0
    coeffs[..., 1] = v0
    coeffs[..., 2] = 0.5 * a0
    coeffs[..., 3] = (10.0 * d - 4.0 * e * h + 0.5 * f * h * h) / h**3
    coeffs[..., 4] = (-15.0 * d + 7.0 * e * h - f * h * h) / h**4
    coeffs[..., 5] = (6.0 * d - 3.0 * e * h + 0.5 * f * h * h) / h**5
    return coeffs


def spline_knots(t: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Slopes and second derivatives (each (n, 3)) at the knots of the C2 cubic spline through y."""
    slopes = np.stack([spline_slopes(t, np.ascontiguousarray(y[:, j])) for j in range(3)], axis=1)
    h = np.diff(t)[:, None]
    chord = np.diff(y, axis=0) / h
    curvature = np.empty_like(y)
    curvature[:-1] = (6.0 * chord - 4.0 * slopes[:-1] - 2.0 * slopes[1:]) / h
    curvature[-1] = (-6.0 * chord[-1] + 2.0 * slopes[-2] + 4.0 * slopes[-1]) / h[-1]
    return slopes, curvature


def follow_samples(samples: GaitSamples, why: str) -> SampledGait:
    """The file's own trajectory: the quintic Hermite through its samples (module docstring)."""
    t = np.ascontiguousarray(samples.t)
    if samples.ddq is not None:
        dq, ddq = samples.dq, samples.ddq
        how = "quintic Hermite on the file's (q, q̇, q̈)"
    elif samples.dq is not None:
        dq = samples.dq
        ddq, _ = spline_knots(t, dq)
        how = "quintic Hermite on the file's (q, q̇), q̈ from the C2 cubic spline through q̇"
    else:
        dq, ddq = spline_knots(t, samples.q)
        how = "C2 cubic spline through q (not-a-knot ends)"
    provenance = GaitProvenance(
        file=str(samples.path), samples=samples.n, span_s=samples.span_s,
        sample_rate_hz=1.0 / samples.median_step_s, columns=samples.columns, looped=False,
        period_s=None, why=why, interpolation=how, harmonics=None,
        residual_rms=(0.0, 0.0, 0.0), residual_max=(0.0, 0.0, 0.0))
    gait = SampledGait(t, quintic_hermite(t, samples.q, dq, ddq), provenance)
    rms, worst = _residuals(gait, t, samples.q)
    return replace(gait, provenance=replace(provenance, residual_rms=rms, residual_max=worst))


def _design(t: np.ndarray, omega: float, harmonics: int, derivative: int) -> np.ndarray:
    """Columns [1, cos nωt, sin nωt] (or their derivatives) for a least-squares fit."""
    cols = [np.full_like(t, 1.0 if derivative == 0 else 0.0)]
    for n in range(1, harmonics + 1):
        w = n * omega
        c, s = np.cos(w * t), np.sin(w * t)
        if derivative == 0:
            cols += [c, s]
        elif derivative == 1:
            cols += [-w * s, w * c]
        else:
            cols += [-w * w * c, -w * w * s]
    return np.stack(cols, axis=1)


def fit_fourier(t, positions, period_s: float, harmonics: int, source: str,
                velocities=None, accelerations=None) -> FourierGait:
    """Least-squares Fourier fit of (n, 3) samples; derivatives, when given, join the fit.

    Each block (positions, velocities, accelerations) is weighted by the inverse of
    its RMS so that all count alike. The provenance's residuals are the positions'.
    """
    t = np.asarray(t, dtype=np.float64)
    positions = np.asarray(positions, dtype=np.float64)
    omega = 2.0 * math.pi / period_s
    cos_coeffs = np.zeros((3, harmonics + 1))
    sin_coeffs = np.zeros((3, harmonics + 1))
    blocks = [(0, positions), (1, velocities), (2, accelerations)]
    for j in range(3):
        rows, rhs = [], []
        for derivative, data in blocks:
            if data is None:
                continue
            col = np.asarray(data, dtype=np.float64)[:, j]
            weight = 1.0 / max(float(np.sqrt(np.mean(col**2))), 1e-12)
            rows.append(_design(t, omega, harmonics, derivative) * weight)
            rhs.append(col * weight)
        coef, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
        cos_coeffs[j, 0] = coef[0]
        cos_coeffs[j, 1:] = coef[1::2]
        sin_coeffs[j, 1:] = coef[2::2]
    columns = ", ".join(["q"] + ["dq"] * (velocities is not None) + ["ddq"] * (accelerations is not None))
    provenance = GaitProvenance(
        file=source, samples=len(t), span_s=float(t[-1] - t[0]),
        sample_rate_hz=1.0 / float(np.median(np.diff(t))), columns=columns,
        looped=True, period_s=float(period_s), why="a loop", harmonics=harmonics,
        interpolation=f"Fourier series, {harmonics} harmonics (to {harmonics / period_s:.3g} Hz), "
                      f"least squares on {columns}",
        residual_rms=(0.0, 0.0, 0.0), residual_max=(0.0, 0.0, 0.0))
    gait = FourierGait(float(period_s), cos_coeffs, sin_coeffs, provenance)
    rms, worst = _residuals(gait, t, positions)
    return replace(gait, provenance=replace(provenance, residual_rms=rms, residual_max=worst))


def loop_harmonics(period_s: float, step_s: float) -> int:
    """Every harmonic the samples resolve (below their Nyquist rate), up to ``LOOP_BAND_HZ``."""
    per_loop = int(round(period_s / step_s))
    return max(0, min((per_loop - 1) // 2, int(math.floor(LOOP_BAND_HZ * period_s + 1e-9))))


def seam_jump(t: np.ndarray, y: np.ndarray, period_s: float, harmonics: int) -> np.ndarray:
    """How far a loop's first sample lies from where its last is heading, (3,).

    y over one loop is fitted by the loop's Fourier series plus J times a sawtooth that
    falls from +1/2 at the first sample to −1/2 at the period: the series is smooth across
    the seam, the sawtooth jumps by 1 there, so J is the jump (exactly 0 for a loop that
    closes within the band, whatever the sample rate).
    """
    t = np.asarray(t, dtype=np.float64)
    design = np.hstack([_design(t, 2.0 * math.pi / period_s, harmonics, 0), (0.5 - t / period_s)[:, None]])
    coef, *_ = np.linalg.lstsq(design, np.asarray(y, dtype=np.float64), rcond=None)
    return coef[-1]


def loop_samples(samples: GaitSamples, period_s: float, why: str, *, check_seam: bool) -> FourierGait:
    """The file as a loop of ``period_s`` (module docstring), or GaitFileError with every reason."""
    path, step = samples.path, samples.median_step_s
    covered = samples.span_s + step
    if not period_s >= MIN_LOOP_PERIOD_S:
        raise GaitFileError(f"{path}: gait period {period_s!r} s is shorter than {MIN_LOOP_PERIOD_S:g} s, "
                            f"no stride is")
    if period_s > covered * (1 + 1e-9):
        raise GaitFileError(f"{path}: gait period {period_s:.6g} s is longer than the file "
                            f"({samples.n} samples, {covered:.6g} s with its last step): a loop needs "
                            f"one whole stride of samples")
    harmonics = loop_harmonics(period_s, step)
    blocks = 1 + (samples.dq is not None) + (samples.ddq is not None)
    if samples.n * blocks * (2 * harmonics + 1) > MAX_FIT_ELEMENTS:
        raise GaitFileError(f"{path}: {samples.n} samples looped at {period_s:.6g} s need a "
                            f"{samples.n * blocks} × {2 * harmonics + 1} least-squares fit, over the "
                            f"{MAX_FIT_ELEMENTS:.3g} elements allowed: give a shorter file")
    gait = fit_fourier(samples.t, samples.q, period_s, harmonics, str(path), samples.dq, samples.ddq)
    problems = []
    if check_seam:
        jumps = [f"{POSITION_COLUMNS[j]} jumps by {_length(v, j)} (tolerance {_length(JUMP_TOLERANCE[j], j)})"
                 for j, v in enumerate(seam_jump(samples.t, samples.q, period_s, harmonics))
                 if abs(v) > JUMP_TOLERANCE[j]]
        if samples.dq is not None:
            units = ("m/s", "rad/s", "rad/s")
            jumps += [f"{VELOCITY_COLUMNS[j]} by {v:+.3g} {units[j]} "
                      f"(tolerance {VELOCITY_JUMP_TOLERANCE[j]:g})"
                      for j, v in enumerate(seam_jump(samples.t, samples.dq, period_s, harmonics))
                      if abs(v) > VELOCITY_JUMP_TOLERANCE[j]]
        if jumps:
            problems.append(f"it does not close on itself: from its last row ({samples.span_s:.6g} s) to "
                            f"its first, " + ", ".join(jumps))
    rms = gait.provenance.residual_rms
    over = [f"{POSITION_COLUMNS[j]} {_length(rms[j], j)} (tolerance {_length(RESIDUAL_TOLERANCE[j], j)})"
            for j in range(3) if rms[j] > RESIDUAL_TOLERANCE[j]]
    if over:
        problems.append(f"its {harmonics}-harmonic loop fit (to {LOOP_BAND_HZ:g} Hz) leaves an RMS residual "
                        f"of " + ", ".join(over) + " against its samples (noise, or strides that differ)")
    if problems:
        fix = ("trim it to whole strides, give its stride period (--gait-period S, parameter gait_period_s), "
               "or run no longer than the file" if check_seam else
               "check the period, or average the strides into one loop")
        raise GaitFileError(f"{path}: looped with period {period_s:.6g} s ({why}), but "
                            + "; ".join(problems) + f"; {fix}")
    return replace(gait, provenance=replace(gait.provenance, why=why))


def gait_from_samples(samples: GaitSamples, *, period_s: float | None = None,
                      last_sample_s: float = math.inf) -> GaitReference:
    """Follow, or loop, a checked file by the rules of the module docstring."""
    if period_s is not None:
        return loop_samples(samples, float(period_s), "the gait period given", check_seam=False)
    if samples.span_s + TIME_SLACK_S >= last_sample_s:
        return follow_samples(samples, f"it covers the run to {last_sample_s:.6g} s")
    until = "a run without end" if math.isinf(last_sample_s) else f"the run to {last_sample_s:.6g} s"
    return loop_samples(samples, samples.span_s + samples.median_step_s,
                        f"one loop: the file is shorter than {until}", check_seam=True)


# --- the bundled CSU treadmill recording -------------------------------------------

@dataclass(frozen=True)
class CsuStrides:
    """Joint angles derived from the CSU markers over whole right strides."""

    t: np.ndarray  # s since the first heel strike
    q: np.ndarray  # (n, 3): q1 m (z down), q2 rad, q3 rad
    heel_strikes_s: np.ndarray  # in the file's time base
    stride_s: float


def _fill_gaps(t: np.ndarray, column: np.ndarray) -> np.ndarray:
    missing = np.isnan(column)
    if not missing.any():
        return column
    filled = column.copy()
    filled[missing] = np.interp(t[missing], t[~missing], column[~missing])
    return filled


def _rising_crossings(t: np.ndarray, signal: np.ndarray, level: float) -> np.ndarray:
    idx = np.nonzero((signal[:-1] < level) & (signal[1:] >= level))[0]
    frac = (level - signal[idx]) / (signal[idx + 1] - signal[idx])
    return t[idx] + frac * (t[idx + 1] - t[idx])


def data_file(relative: str) -> Path:
    # Imported when used: `python -m prosthesis_core.data_files` runs that module as __main__,
    # and a copy imported beforehand by the package (through this one) makes runpy warn.
    from .data_files import data_file as lookup

    return lookup(relative)


def __getattr__(name: str):
    # Looked up when used, not at import: the core imports (and runs a user's gait) without them.
    if name == "DATA_DIR":
        return data_file("gait")
    if name == "CSU_FILE":
        return data_file(CSU_NAME)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def load_csu_strides(path: Path | None = None) -> CsuStrides:
    """q1, q2, q3 over the complete right strides of the CSU file (SOURCE.md recipe; default:
    the bundled one).

    Heel strikes are where the right belt's vertical GRF rises through 50 N; the
    few missing marker samples are filled by linear interpolation in time.
    """
    path = data_file(CSU_NAME) if path is None else Path(path)
    raw = np.genfromtxt(path, comments="%")
    t = raw[:, 0]
    hip_x, hip_y, knee_x, knee_y, ankle_x, ankle_y = (_fill_gaps(t, raw[:, c]) for c in range(3, 9))
    vertical_grf = raw[:, 14]
    strikes = _rising_crossings(t, vertical_grf, HEEL_STRIKE_THRESHOLD_N)
    if len(strikes) < 2:
        raise GaitFileError(f"{path}: fewer than two heel strikes, no whole stride")
    window = (t >= strikes[0]) & (t < strikes[-1])
    thigh = np.arctan2(hip_y - knee_y, knee_x - hip_x)
    shank = np.arctan2(knee_y - ankle_y, ankle_x - knee_x)
    q1 = -(hip_y - hip_y[window].mean())
    q = np.stack([q1, thigh, shank - thigh], axis=1)[window]
    stride = float((strikes[-1] - strikes[0]) / (len(strikes) - 1))
    return CsuStrides(t[window] - strikes[0], q, strikes, stride)


def csu_gait(harmonics: int = CSU_HARMONICS, path: Path | None = None) -> FourierGait:
    """The bundled default gait: t = 0 at a right heel strike.

    The project's own derivation (data/gait/README.md), not a user's file: the strides are
    averaged into one loop and filtered to the leg2d.m band, so its residual (stride-to-stride
    variation and marker noise) is reported, not held to ``RESIDUAL_TOLERANCE``.
    """
    path = data_file(CSU_NAME) if path is None else Path(path)
    strides = load_csu_strides(path)
    n_strides = len(strides.heel_strikes_s) - 1
    gait = fit_fourier(strides.t, strides.q, strides.stride_s, harmonics,
                       source=f"CSU treadmill data ({path.name}), {n_strides} strides")
    return replace(gait, provenance=replace(
        gait.provenance, columns="q (from the hip, knee and ankle markers)",
        why=f"the bundled gait: {n_strides} right strides averaged into one, heel strike at t = 0"))


def load_gait(path=None, *, period_s: float | None = None, last_sample_s: float = math.inf) -> GaitReference:
    """The bundled CSU gait, or a user's CSV when a path is given.

    ``period_s``: loop the file at this period (a recording of whole strides);
    ``last_sample_s``: the trial's last control sample (inf: a run without end), which
    decides whether the file covers the run or is looped.
    """
    if path is None:
        if period_s is not None:
            raise GaitFileError("a gait period needs a gait file: the bundled gait's stride comes "
                                "from its own heel strikes")
        return csu_gait()
    return gait_from_samples(read_gait_csv(path), period_s=period_s, last_sample_s=last_sample_s)
