"""Desired gait qd(t): a smooth periodic reference with continuous q̇d and q̈d.

The reference is a Fourier series fitted by least squares over whole strides, so
the gait loops seamlessly and its derivatives are exact. Two sources:

* the bundled Cleveland State treadmill recording (``data/gait``, see SOURCE.md),
  from which q1, q2, q3 are derived from the hip, knee and ankle markers;
* a user CSV with header ``t,q1,q2,q3`` (s, m, rad, rad), optionally followed by
  ``dq1,dq2,dq3`` and ``ddq1,ddq2,ddq3``; one loop of the gait.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit

DATA_DIR = Path(__file__).resolve().parent.parent / "data" / "gait"
CSU_FILE = DATA_DIR / "gtk_leg2d_rawdata.txt"
CSU_HARMONICS = 8  # ≈ 6.7 Hz at the 1.195 s stride, the leg2d.m 6 Hz filter's band
HEEL_STRIKE_THRESHOLD_N = 50.0
MIN_CSV_ROWS = 10

POSITION_COLUMNS = ("q1", "q2", "q3")
VELOCITY_COLUMNS = ("dq1", "dq2", "dq3")
ACCELERATION_COLUMNS = ("ddq1", "ddq2", "ddq3")


class GaitFileError(ValueError):
    """A gait file that cannot be used; the message names file, column and row."""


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


@dataclass(frozen=True)
class GaitReference:
    """A periodic desired trajectory: Fourier coefficients and how well they fit."""

    period_s: float
    cos_coeffs: np.ndarray  # (3, H + 1); column 0 is the mean
    sin_coeffs: np.ndarray  # (3, H + 1); column 0 unused (zero)
    source: str
    fit_rms: tuple[float, float, float]  # position fit residual, m / rad

    @property
    def harmonics(self) -> int:
        return self.cos_coeffs.shape[1] - 1

    @property
    def omega(self) -> float:
        return 2.0 * math.pi / self.period_s

    def sample(self, t: float) -> np.ndarray:
        """[qd(3), q̇d(3), q̈d(3)] at time t (s)."""
        out = np.empty(9)
        fourier_sample(self.cos_coeffs, self.sin_coeffs, self.omega, float(t), out)
        return out

    def grid(self, n_samples: int, rate_hz: float) -> np.ndarray:
        """The reference at samples k / rate_hz, k = 0 … n − 1, shape (n, 9)."""
        out = np.empty((n_samples, 9))
        fourier_grid(self.cos_coeffs, self.sin_coeffs, self.omega, n_samples, float(rate_hz), out)
        return out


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
                velocities=None, accelerations=None) -> GaitReference:
    """Least-squares Fourier fit of (n, 3) samples; derivatives, when given, join the fit.

    Each block (positions, velocities, accelerations) is weighted by the inverse of
    its RMS so that all count alike.
    """
    t = np.asarray(t, dtype=np.float64)
    omega = 2.0 * math.pi / period_s
    cos_coeffs = np.zeros((3, harmonics + 1))
    sin_coeffs = np.zeros((3, harmonics + 1))
    fit_rms = []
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
        residual = _design(t, omega, harmonics, 0) @ coef - np.asarray(positions)[:, j]
        fit_rms.append(float(np.sqrt(np.mean(residual**2))))
    return GaitReference(period_s, cos_coeffs, sin_coeffs, source, tuple(fit_rms))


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


def load_csu_strides(path: Path = CSU_FILE) -> CsuStrides:
    """q1, q2, q3 over the complete right strides of the CSU file (SOURCE.md recipe).

    Heel strikes are where the right belt's vertical GRF rises through 50 N; the
    few missing marker samples are filled by linear interpolation in time.
    """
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


def csu_gait(harmonics: int = CSU_HARMONICS, path: Path = CSU_FILE) -> GaitReference:
    """The bundled default gait: t = 0 at a right heel strike."""
    strides = load_csu_strides(path)
    return fit_fourier(strides.t, strides.q, strides.stride_s, harmonics,
                       source=f"CSU treadmill data ({path.name}), {len(strides.heel_strikes_s) - 1} strides")


# --- user CSV files ---------------------------------------------------------------

def _parse_float(path: Path, row: int, column: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise GaitFileError(f"{path}: row {row}, column {column}: {text!r} is not a number") from None
    if not math.isfinite(value):
        raise GaitFileError(f"{path}: row {row}, column {column}: {text!r} is not finite")
    return value


def load_gait_csv(path, harmonics: int = 10) -> GaitReference:
    """A user's gait: one loop, looped periodically (period = span + one sample).

    Rows are numbered as lines in the file (the header is row 1).
    """
    path = Path(path)
    if not path.is_file():
        raise GaitFileError(f"{path}: no such file")
    with path.open(newline="", encoding="utf-8-sig") as handle:
        reader = csv.reader(handle)
        header = [h.strip() for h in next(reader, [])]
        rows = [(n, line) for n, line in enumerate(reader, start=2) if any(c.strip() for c in line)]
    allowed = ("t",) + POSITION_COLUMNS + VELOCITY_COLUMNS + ACCELERATION_COLUMNS
    for name in ("t",) + POSITION_COLUMNS:
        if name not in header:
            raise GaitFileError(f"{path}: row 1 (header), column {name!r} missing "
                                f"(header must start t,q1,q2,q3)")
    unknown = [h for h in header if h not in allowed]
    if unknown:
        raise GaitFileError(f"{path}: row 1 (header), unknown column(s) {unknown}; "
                            f"allowed: {', '.join(allowed)}")
    repeated = sorted({h for h in header if header.count(h) > 1})
    if repeated:
        raise GaitFileError(f"{path}: row 1 (header), column(s) {repeated} appear more than once")
    has_dq = any(c in header for c in VELOCITY_COLUMNS)
    has_ddq = any(c in header for c in ACCELERATION_COLUMNS)
    groups = [("t",), POSITION_COLUMNS]
    if has_dq:
        groups.append(VELOCITY_COLUMNS)
    if has_ddq:
        if not has_dq:
            raise GaitFileError(f"{path}: row 1 (header), columns {', '.join(ACCELERATION_COLUMNS)} "
                                f"need {', '.join(VELOCITY_COLUMNS)} too")
        groups.append(ACCELERATION_COLUMNS)
    for group in groups:
        for name in group:
            if name not in header:
                raise GaitFileError(f"{path}: row 1 (header), column {name!r} missing")
    if len(rows) < MIN_CSV_ROWS:
        raise GaitFileError(f"{path}: {len(rows)} data rows, at least {MIN_CSV_ROWS} needed")
    index = {name: header.index(name) for group in groups for name in group}
    values = {name: np.empty(len(rows)) for name in index}
    for i, (row, line) in enumerate(rows):
        if len(line) != len(header):
            raise GaitFileError(f"{path}: row {row} has {len(line)} fields, the header has {len(header)}")
        for name, col in index.items():
            values[name][i] = _parse_float(path, row, name, line[col])
        if i and values["t"][i] <= values["t"][i - 1]:
            raise GaitFileError(f"{path}: row {row}, column t: time {values['t'][i]} does not "
                                f"increase (previous {values['t'][i - 1]})")
    t = values["t"] - values["t"][0]
    period = float(t[-1] + np.median(np.diff(t)))
    harmonics = min(harmonics, (len(rows) - 1) // 2)
    stack = lambda names: np.stack([values[n] for n in names], axis=1)  # noqa: E731
    return fit_fourier(t, stack(POSITION_COLUMNS), period, harmonics, source=str(path),
                       velocities=stack(VELOCITY_COLUMNS) if has_dq else None,
                       accelerations=stack(ACCELERATION_COLUMNS) if has_ddq else None)


def load_gait(path=None) -> GaitReference:
    """The bundled CSU gait, or a user's CSV when a path is given."""
    return csu_gait() if path is None else load_gait_csv(path)
