"""A user's gait CSV, read and checked: used as given, or refused with the reason.

The format: UTF-8 text (a byte-order mark is allowed), comma-separated, a header row
``t,q1,q2,q3`` (s, m, rad, rad), optionally followed by ``dq1,dq2,dq3`` (m/s, rad/s) and
then ``ddq1,ddq2,ddq3`` (m/s², rad/s²), one sample per row. q1 is the hip's vertical
displacement (z down), q2 the thigh angle from the forward horizontal, q3 the knee flexion.

Every rule below refuses the file with a :class:`GaitFileError` naming the file, the row
(rows are lines of the file, the header is row 1), the column and the value:

* text: UTF-8, no NUL bytes; the header names each column once; every row has every field;
* at least ``MIN_ROWS`` and at most ``MAX_ROWS`` data rows;
* every value a finite number;
* time strictly increasing, each step within [``MIN_STEP_S``, ``MAX_STEP_S``]: a smaller
  step is not seconds (or a duplicated row), a larger one a gap or a file too coarse for
  the gait's content (up to ~7 Hz) to be interpolated. Uneven steps inside that range are
  used as they are;
* plausibility (a file in degrees, millimetres or another unit is refused, not
  misread): q within the leg's travel ``JOINT_RANGE``; |q̇| within ``SPEED_LIMIT`` both as
  given and as implied by consecutive positions; |q̈| within ``ACCELERATION_LIMIT``;
* consistency: a dq column agrees with the time derivative of its q column, a ddq column
  with that of its dq, within ``DERIVATIVE_AGREEMENT`` of the column's RMS plus
  ``DERIVATIVE_FLOOR`` (a sign, unit or column mix-up is refused; measurement noise is not).
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .text_file import decode_text

POSITION_COLUMNS = ("q1", "q2", "q3")
VELOCITY_COLUMNS = ("dq1", "dq2", "dq3")
ACCELERATION_COLUMNS = ("ddq1", "ddq2", "ddq3")
ALLOWED_COLUMNS = ("t",) + POSITION_COLUMNS + VELOCITY_COLUMNS + ACCELERATION_COLUMNS
UNITS = {"q": ("m", "rad", "rad"), "dq": ("m/s", "rad/s", "rad/s"), "ddq": ("m/s²", "rad/s²", "rad/s²")}

MIN_ROWS = 10
MAX_ROWS = 1_000_000  # over 16 min at 1 kHz; the file is held in memory as (rows, 10) floats
MIN_STEP_S = 1e-5  # 100 kHz
# 50 Hz: seven samples per period of the gait's ~7 Hz content. The bundled gait sampled at
# 50 Hz (q alone) is followed within 0.19 mrad, q̈ within 16 % of its peak (docs/reproduction.md).
MAX_STEP_S = 0.02
# The leg's travel (m, rad, rad): hip within the offline loop's ±0.5 m divergence bound, the
# thigh below the horizontal, the knee from slight hyperextension to full flexion. A file in
# degrees (thigh 66–99, knee 3–65 over a stride) or millimetres lies outside.
JOINT_RANGE = ((-0.5, 0.5), (0.0, math.pi), (-0.5, 2.8))
# Well beyond running (walking peaks: 0.3 m/s, 4 rad/s, 8 rad/s; 5 m/s², 60, 200 rad/s²).
SPEED_LIMIT = (5.0, 30.0, 30.0)  # m/s, rad/s, rad/s
ACCELERATION_LIMIT = (200.0, 2000.0, 2000.0)  # m/s², rad/s², rad/s²
DERIVATIVE_AGREEMENT = 0.25  # of the column's RMS
DERIVATIVE_FLOOR = {"dq": (0.05, 0.1, 0.1), "ddq": (2.5, 5.0, 5.0)}  # m/s | rad/s, m/s² | rad/s²
DIFFERENCE_HALF_WIDTH_S = 0.005  # central differences over ±5 ms for the consistency check


class GaitFileError(ValueError):
    """A gait file that cannot be used; the message (one line) names file, row, column and value."""


@dataclass(frozen=True)
class GaitSamples:
    """A checked gait file: time from its first row, the values exactly as written."""

    path: Path
    t: np.ndarray  # (n,) s, t − t[0] of the file
    q: np.ndarray  # (n, 3) m, rad, rad
    dq: np.ndarray | None  # (n, 3) or None when the file has no dq columns
    ddq: np.ndarray | None
    rows: np.ndarray  # (n,) the file row of each sample

    @property
    def n(self) -> int:
        return len(self.t)

    @property
    def span_s(self) -> float:
        return float(self.t[-1])

    @property
    def median_step_s(self) -> float:
        return float(np.median(np.diff(self.t)))

    @property
    def columns(self) -> str:
        return ", ".join(["q"] + ["dq"] * (self.dq is not None) + ["ddq"] * (self.ddq is not None))


def _fail(path: Path, text: str):
    raise GaitFileError(f"{path}: {text}")


def _read_table(path: Path) -> tuple[list[str], list[tuple[int, list[str]]]]:
    if not path.is_file():
        _fail(path, "no such file" if not path.exists() else "not a regular file")
    try:
        data = path.read_bytes()
    except OSError as exc:
        _fail(path, f"cannot be read ({exc.strerror or exc})")
    reader = csv.reader(io.StringIO(decode_text(path, data, GaitFileError, "row"), newline=""))
    try:
        header = [h.strip() for h in next(reader, [])]
        if not header:
            _fail(path, "empty: no header row (t,q1,q2,q3)")
        rows = []
        for line in reader:
            if any(c.strip() for c in line):
                rows.append((reader.line_num, line))
                if len(rows) > MAX_ROWS:
                    _fail(path, f"more than {MAX_ROWS} data rows (row {reader.line_num}); cut the file "
                                f"to the trial")
    except csv.Error as exc:
        _fail(path, f"row {reader.line_num}: not CSV ({exc})")
    return header, rows


def _check_header(path: Path, header: list[str]) -> list[str]:
    """The column names the file uses, in groups t, q, [dq, [ddq]]."""
    for name in ("t",) + POSITION_COLUMNS:
        if name not in header:
            _fail(path, f"row 1 (header), column {name!r} missing (header must start t,q1,q2,q3)")
    unknown = [h for h in header if h not in ALLOWED_COLUMNS]
    if unknown:
        _fail(path, f"row 1 (header), unknown column(s) {unknown}; allowed: {', '.join(ALLOWED_COLUMNS)}")
    repeated = sorted({h for h in header if header.count(h) > 1})
    if repeated:
        _fail(path, f"row 1 (header), column(s) {repeated} appear more than once")
    has_dq = any(c in header for c in VELOCITY_COLUMNS)
    has_ddq = any(c in header for c in ACCELERATION_COLUMNS)
    if has_ddq and not has_dq:
        _fail(path, f"row 1 (header), columns {', '.join(ACCELERATION_COLUMNS)} need "
                    f"{', '.join(VELOCITY_COLUMNS)} too")
    names = ["t", *POSITION_COLUMNS]
    for present, group in ((has_dq, VELOCITY_COLUMNS), (has_ddq, ACCELERATION_COLUMNS)):
        if present:
            for name in group:
                if name not in header:
                    _fail(path, f"row 1 (header), column {name!r} missing")
            names += group
    return names


def _parse(path: Path, header: list[str], names: list[str], rows) -> dict[str, np.ndarray]:
    index = {name: header.index(name) for name in names}
    values = {name: np.empty(len(rows)) for name in names}
    for i, (row, line) in enumerate(rows):
        if len(line) != len(header):
            _fail(path, f"row {row} has {len(line)} fields, the header has {len(header)}")
        for name, col in index.items():
            text = line[col]
            try:
                value = float(text)
            except ValueError:
                _fail(path, f"row {row}, column {name}: {text.strip()[:40]!r} is not a number")
            if not math.isfinite(value):
                _fail(path, f"row {row}, column {name}: {text.strip()[:40]!r} is not finite")
            values[name][i] = value
    return values


def _check_time(path: Path, t: np.ndarray, rows: np.ndarray) -> None:
    """The first step, in file order, that does not increase or lies outside the limits."""
    step = np.diff(t)
    # MAX_STEP_S with a relative margin: 50 Hz written in decimals passes.
    bad = np.nonzero(~((step >= MIN_STEP_S) & (step <= MAX_STEP_S * (1 + 1e-9))))[0]
    if not bad.size:
        return
    i = int(bad[0])
    where = f"rows {rows[i]}–{rows[i + 1]}, column t: time step {step[i]:.6g} s ({t[i]:.9g} → {t[i + 1]:.9g})"
    if not step[i] > 0:
        _fail(path, f"row {rows[i + 1]}, column t: time {t[i + 1]:.9g} does not increase "
                    f"(previous {t[i]:.9g})")
    if step[i] < MIN_STEP_S:
        _fail(path, f"{where} is below {MIN_STEP_S:g} s (over 100 kHz): is t in seconds?")
    _fail(path, f"{where} exceeds {MAX_STEP_S:g} s: a gap in the recording, or sampled below 50 Hz "
                f"(resample it at 50 Hz or faster, without gaps)")


def _hint(kind: str, joint: int, value: float) -> str:
    if kind == "q" and joint > 0 and abs(value) > JOINT_RANGE[joint][1]:
        return ": degrees? the file must be in radians"
    if kind == "q" and joint == 0:
        return ": millimetres? q1 is in metres"
    if kind != "q" and joint > 0:
        return ": degrees? the file must be in radians"
    return ""


def _check_bounds(path: Path, kind: str, values: np.ndarray, rows: np.ndarray) -> None:
    names = {"q": POSITION_COLUMNS, "dq": VELOCITY_COLUMNS, "ddq": ACCELERATION_COLUMNS}[kind]
    for j in range(3):
        if kind == "q":
            lo, hi = JOINT_RANGE[j]
            bad = np.nonzero((values[:, j] < lo) | (values[:, j] > hi))[0]
            limit = f"outside the leg's travel [{lo:g}, {hi:.4g}] {UNITS['q'][j]}"
        else:
            bound = (SPEED_LIMIT if kind == "dq" else ACCELERATION_LIMIT)[j]
            bad = np.nonzero(np.abs(values[:, j]) > bound)[0]
            limit = f"beyond the plausible ±{bound:g} {UNITS[kind][j]}"
        if bad.size:
            i = bad[0]
            _fail(path, f"row {rows[i]}, column {names[j]}: {values[i, j]:.9g} is {limit}"
                        f"{_hint(kind, j, values[i, j])}")


def _check_implied_speed(path: Path, t: np.ndarray, q: np.ndarray, rows: np.ndarray) -> None:
    """The speed the positions imply, over ±5 ms (so that sample noise at a high rate is not
    taken for speed): a jump in q, or a time column in the wrong unit, shows here."""
    idx, speed = central_difference(t, q)
    for j in range(3):
        bad = np.nonzero(np.abs(speed[:, j]) > SPEED_LIMIT[j])[0]
        if bad.size:
            i = idx[bad[0]]
            _fail(path, f"around row {rows[i]}, column {POSITION_COLUMNS[j]}: the positions move at "
                        f"{speed[bad[0], j]:.3g} {UNITS['dq'][j]} (row {rows[i]}: {q[i, j]:.9g}), beyond "
                        f"the plausible ±{SPEED_LIMIT[j]:g}: a jump in the data, or t not in seconds")


def central_difference(t: np.ndarray, y: np.ndarray, half_width_s: float = DIFFERENCE_HALF_WIDTH_S):
    """dy/dt at the interior samples over ±w samples (w from ``half_width_s`` and the median
    step); returns (indices, derivative (m, k))."""
    w = max(1, int(round(half_width_s / float(np.median(np.diff(t))))))
    w = min(w, (len(t) - 1) // 2)
    idx = np.arange(w, len(t) - w)
    return idx, (y[idx + w] - y[idx - w]) / (t[idx + w] - t[idx - w])[:, None]


def _check_agreement(path: Path, t: np.ndarray, base: np.ndarray, given: np.ndarray, kind: str,
                     rows: np.ndarray) -> None:
    idx, derived = central_difference(t, base)
    names = VELOCITY_COLUMNS if kind == "dq" else ACCELERATION_COLUMNS
    of = "q" if kind == "dq" else "dq"
    for j in range(3):
        rms_given = float(np.sqrt(np.mean(given[idx, j] ** 2)))
        misfit = float(np.sqrt(np.mean((given[idx, j] - derived[:, j]) ** 2)))
        allowed = DERIVATIVE_AGREEMENT * rms_given + DERIVATIVE_FLOOR[kind][j]
        if misfit > allowed:
            worst = int(idx[np.argmax(np.abs(given[idx, j] - derived[:, j]))])
            _fail(path, f"column {names[j]} does not agree with the time derivative of {of}{j + 1}: "
                        f"RMS difference {misfit:.3g} {UNITS[kind][j]} (allowed {allowed:.3g}: "
                        f"{DERIVATIVE_AGREEMENT:.0%} of its RMS {rms_given:.3g} "
                        f"+ {DERIVATIVE_FLOOR[kind][j]:g}); "
                        f"worst at row {rows[worst]}: {given[worst, j]:.9g}: a sign, unit or column mix-up?")


def read_gait_csv(path) -> GaitSamples:
    """The file's samples after every check of the module docstring."""
    path = Path(path)
    header, table = _read_table(path)
    names = _check_header(path, header)
    if len(table) < MIN_ROWS:
        _fail(path, f"{len(table)} data rows, at least {MIN_ROWS} needed")
    values = _parse(path, header, names, table)
    rows = np.array([row for row, _ in table])
    t = values["t"]
    _check_time(path, t, rows)
    stack = lambda group: np.stack([values[n] for n in group], axis=1)  # noqa: E731
    q = stack(POSITION_COLUMNS)
    dq = stack(VELOCITY_COLUMNS) if "dq1" in values else None
    ddq = stack(ACCELERATION_COLUMNS) if "ddq1" in values else None
    _check_bounds(path, "q", q, rows)
    _check_implied_speed(path, t, q, rows)
    for kind, block in (("dq", dq), ("ddq", ddq)):
        if block is not None:
            _check_bounds(path, kind, block, rows)
    t = t - t[0]
    if dq is not None:
        _check_agreement(path, t, q, dq, "dq", rows)
    if ddq is not None:
        _check_agreement(path, t, dq, ddq, "ddq", rows)
    return GaitSamples(path, t, q, dq, ddq, rows)
