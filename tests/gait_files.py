"""Gait CSVs for the tests: a known smooth gait-like function, the bundled gait sampled into a
file, and the bad files of the CLI table (each with the words its refusal must name)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

# A periodic gait-like function with a 0.9 Hz stride and harmonics up to 6.3 Hz (not the
# bundled gait): (amplitude, harmonic, phase) per joint around a mean.
STRIDE_HZ = 0.9
COMPONENTS = (
    ((0.01, 1, 0.3), (0.004, 3, 1.0), (0.001, 7, 0.2)),  # q1, m
    ((0.25, 1, 0.1), (0.05, 2, 2.0), (0.01, 6, 0.5)),  # q2, rad
    ((0.45, 1, 1.3), (0.12, 3, 0.4), (0.02, 7, 2.2)),  # q3, rad
)
MEANS = (0.0, 1.4, 0.6)
HEADER = ["t", "q1", "q2", "q3"]
DQ = ["dq1", "dq2", "dq3"]
DDQ = ["ddq1", "ddq2", "ddq3"]


def smooth(t, derivative: int = 0) -> np.ndarray:
    """The d-th time derivative of the known function at times t, shape (n, 3)."""
    t = np.asarray(t, dtype=np.float64)
    out = []
    for mean, comps in zip(MEANS, COMPONENTS, strict=True):
        v = np.full_like(t, mean if derivative == 0 else 0.0)
        for a, n, phase in comps:
            w = 2 * math.pi * STRIDE_HZ * n
            v = v + a * w**derivative * np.sin(w * t + phase + derivative * math.pi / 2)
        out.append(v)
    return np.stack(out, axis=-1)


def smooth_max(derivative: int) -> np.ndarray:
    """max |q^(d)| of the known function over a stride, per joint (a dense grid)."""
    return np.abs(smooth(np.linspace(0.0, 1.0 / STRIDE_HZ, 200_001), derivative)).max(axis=0)


def write_rows(path: Path, header, rows) -> Path:
    path.write_text(",".join(header) + "\n" + "".join(",".join(map(str, r)) + "\n" for r in rows))
    return path


def write_samples(path: Path, t, q, dq=None, ddq=None) -> Path:
    """Every value as Python's repr (round-trips exactly)."""
    blocks, header = [np.asarray(t)[:, None], q], list(HEADER)
    if dq is not None:
        blocks.append(dq)
        header += DQ
    if ddq is not None:
        blocks.append(ddq)
        header += DDQ
    rows = [[repr(float(v)) for v in row] for row in np.hstack(blocks)]
    return write_rows(path, header, rows)


def write_function(path: Path, t, columns: str = "q", function=smooth) -> Path:
    """``function`` (t, derivative) sampled at t into a CSV with columns q | q,dq | q,dq,ddq."""
    return write_samples(path, t, function(t, 0), function(t, 1) if "dq" in columns else None,
                         function(t, 2) if "ddq" in columns else None)


def write_gait(path: Path, gait, t, columns: str = "q", noise: float = 0.0, seed: int = 0) -> Path:
    """A GaitReference sampled at t (plus seeded Gaussian noise on q, m | rad)."""
    r = gait.at(t)
    q = r[:, :3] + noise * np.random.default_rng(seed).standard_normal((len(t), 3))
    return write_samples(path, t, q, r[:, 3:6] if "dq" in columns else None,
                         r[:, 6:9] if "ddq" in columns else None)


BAD_FILE_CASES = (
    "binary", "latin-1", "NUL bytes", "dt 1e-12", "10 s gap", "degrees", "knee in degrees",
    "hip in millimetres", "1e300 in q2", "1e300 in t", "1e300 in dq2", "dq in degrees",
    "dq of the wrong sign", "NaN", "25 Hz", "repeated time", "time step 2 us", "missing column",
    "text value", "ragged row", "empty", "header only")


def bad_files(directory: Path) -> dict[str, tuple[Path, list[str]]]:
    """Name -> (file, words the one-line refusal must contain besides the file's name)."""
    t = np.arange(1200) / 1000.0
    q, dq = smooth(t), smooth(t, 1)

    def rows(tt=t, qq=q, extra=None):
        body = np.hstack([tt[:, None], qq] + ([extra] if extra is not None else []))
        return [[repr(float(v)) for v in r] for r in body]

    cases: dict[str, tuple[Path, list[str]]] = {}

    def add(name, words, header=HEADER, table=None, data: bytes | None = None):
        path = directory / f"{name.replace(' ', '_')}.csv"
        if data is not None:
            path.write_bytes(data)
        else:
            write_rows(path, header, table if table is not None else rows())
        cases[name] = (path, words)

    write_rows(directory / "_good.csv", HEADER, rows())
    lines = (directory / "_good.csv").read_bytes().split(b"\n")
    add("binary", ["row 1", "byte 0x89", "not UTF-8"],
        data=b"\x89PNG\r\n\x1a\n" + bytes(np.random.default_rng(0).integers(0, 256, 4000, dtype=np.uint8)))
    add("latin-1", ["row 2", "byte 0xb0", "Latin-1"],
        data=b"\n".join(lines[:1] + [lines[1] + b" \xb0C"] + lines[2:]))
    add("NUL bytes", ["row 3", "NUL"], data=b"\n".join(lines[:2] + [lines[2] + b"\x00"] + lines[3:]))
    add("dt 1e-12", ["rows 2–3", "column t", "1e-12", "seconds"],
        table=rows(tt=np.arange(1200) * 1e-12))
    gap = t.copy()
    gap[600:] += 10.0
    add("10 s gap", ["rows 601–602", "column t", "10", "gap"], table=rows(tt=gap))
    deg = np.degrees(q)
    deg[:, 0] = q[:, 0]
    add("degrees", ["row 2", "column q2", f"{deg[0, 1]:.9g}", "degrees"], table=rows(qq=deg))
    knee_deg = q.copy()
    knee_deg[:, 2] = np.degrees(q[:, 2])
    first = int(np.argmax(knee_deg[:, 2] > 2.8))
    add("knee in degrees", [f"row {first + 2}", "column q3", "degrees"], table=rows(qq=knee_deg))
    mm = q.copy()
    mm[:, 0] *= 1000.0
    first = int(np.argmax(np.abs(mm[:, 0]) > 0.5))
    add("hip in millimetres", [f"row {first + 2}", "column q1", "millimetres"], table=rows(qq=mm))
    huge = rows()
    huge[40][2] = "1e300"
    add("1e300 in q2", ["row 42", "column q2", "1e+300"], table=huge)
    huge_t = rows()
    huge_t[99][0] = "1e300"
    add("1e300 in t", ["rows 100–101", "column t", "1e+300"], table=huge_t)
    huge_dq = rows(extra=dq)
    huge_dq[7][5] = "1e300"
    add("1e300 in dq2", ["row 9", "column dq2", "1e+300"], header=HEADER + DQ, table=huge_dq)
    dq_deg = dq.copy()
    dq_deg[:, 1] = np.degrees(dq[:, 1])
    first = int(np.argmax(np.abs(dq_deg[:, 1]) > 30.0))
    add("dq in degrees", [f"row {first + 2}", "column dq2", "degrees"], header=HEADER + DQ,
        table=rows(extra=dq_deg))
    add("dq of the wrong sign", ["column dq3", "derivative of q3", "RMS difference"],
        header=HEADER + DQ, table=rows(extra=dq * [1, 1, -1]))
    add("NaN", ["row 8", "column q2", "nan"], table=[r if i != 6 else [r[0], r[1], "nan", r[3]]
                                                   for i, r in enumerate(rows())])
    add("25 Hz", ["rows 2–3", "column t", "0.04", "below 50 Hz"],
        table=rows(tt=np.arange(120) / 25.0, qq=smooth(np.arange(120) / 25.0)))
    back = t.copy()
    back[500] = back[499]
    add("repeated time", ["row 502", "column t", "does not increase"], table=rows(tt=back))
    jitter = t.copy()
    jitter[300] = jitter[299] + 2e-6
    add("time step 2 us", ["rows 301–302", "column t", "2e-06"], table=rows(tt=jitter))
    add("missing column", ["column 'q3'", "row 1"], header=["t", "q1", "q2"],
        table=[r[:3] for r in rows()])
    add("text value", ["row 5", "column q3", "'abc'"],
        table=[r if i != 3 else r[:3] + ["abc"] for i, r in enumerate(rows())])
    add("ragged row", ["row 7", "fields"], table=[r if i != 5 else r[:2] for i, r in enumerate(rows())])
    add("empty", ["empty"], data=b"")
    add("header only", ["0 data rows", "at least 10"], data=lines[0] + b"\n")
    (directory / "_good.csv").unlink()
    assert tuple(cases) == BAD_FILE_CASES
    return cases
