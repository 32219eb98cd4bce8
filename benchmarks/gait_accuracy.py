"""How faithfully a gait file is followed: figures for docs/reproduction.md ("Your own gait").

    .venv/bin/python benchmarks/gait_accuracy.py

1. The bundled gait sampled into files at 1 kHz … 50 Hz, with q alone, (q, dq) or
   (q, dq, ddq): the largest error of the reference followed as given against the gait
   itself between the rows, and q̈'s error as a share of the gait's peak q̈.
2. Table II of the bundled gait given as data (``tuner evaluate --gait``'s core) against the
   default run: the largest relative change over its eleven entries.

Accuracy, not speed: the figures do not depend on the machine's load.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from prosthesis_core.closed_loop import ClosedLoopSettings, simulate  # noqa: E402
from prosthesis_core.gait import csu_gait, load_gait  # noqa: E402
from tests.gait_files import write_gait  # noqa: E402

COLUMNS = ("q", "q,dq", "q,dq,ddq")


def table_entries(result) -> np.ndarray:
    t = result.table
    return np.array([*t.rmse, *t.rmsu, t.cost_e, t.cost_u, t.cost])


def interpolation_errors(directory: Path) -> None:
    gait = csu_gait()
    between = np.linspace(0.0, 4.5, 450_001)
    exact = gait.at(between)
    peak_acc = np.abs(exact[:, 6:9]).max(axis=0)
    print("1. the bundled gait as a file, followed as given: largest error between rows")
    print(f"   {'rate':>7s}  {'columns':9s}  {'q1 (mm)':>9s}  {'q2 (mrad)':>9s}  {'q3 (mrad)':>9s}"
          f"  {'q̈ error / peak q̈ (q1, q2, q3)':>30s}")
    for rate in (1000, 200, 100, 50):
        t = np.arange(int(4.5 * rate) + 1) / rate
        for columns in COLUMNS:
            path = write_gait(directory / f"g{rate}_{columns.replace(',', '_')}.csv", gait, t, columns)
            error = np.abs(load_gait(path, last_sample_s=4.0).at(between) - exact).max(axis=0)
            share = ", ".join(f"{100 * e:.2g} %" for e in error[6:9] / peak_acc)
            print(f"   {rate:5d} Hz  {columns:9s}  {1e3 * error[0]:9.2g}  {1e3 * error[1]:9.2g}  "
                  f"{1e3 * error[2]:9.2g}  {share:>30s}")


def table_ii(directory: Path) -> None:
    gait = csu_gait()
    period = gait.period_s
    strides = np.arange(int(round(3.5 * period * 1000)) + 1) / 1000.0
    one = int(round(period * 1000))
    loop = np.arange(one) * (period / one)
    settings = ClosedLoopSettings()
    default = simulate(settings=settings, gait=gait)
    cases = [
        ("3.5 strides at 1 kHz, q", write_gait(directory / "a.csv", gait, strides), None),
        ("3.5 strides at 1 kHz, q dq ddq", write_gait(directory / "b.csv", gait, strides, "q,dq,ddq"), None),
        ("3.5 strides at 200 Hz, q", write_gait(directory / "c.csv", gait, strides[::5]), None),
        ("3.5 strides at 100 Hz, q", write_gait(directory / "d.csv", gait, strides[::10]), None),
        ("one stride at 1 kHz, looped", write_gait(directory / "e.csv", gait, loop), None),
        ("3.76 strides, --gait-period", write_gait(directory / "f.csv", gait, np.arange(4501) / 1000.0,
                                                    "q,dq,ddq"), period),
    ]
    print(f"\n2. Table II of the bundled gait given as data (default run: Cost {default.table.cost:.6f})")
    for name, path, gait_period in cases:
        given = load_gait(path, period_s=gait_period, last_sample_s=settings.last_sample_s)
        result = simulate(settings=settings, gait=given)
        change = np.max(np.abs(table_entries(result) / table_entries(default) - 1))
        print(f"   {name:32s} Cost {result.table.cost:.6f}  largest relative change {change:.2g}"
              f"  ({given.provenance.interpolation})")


def main() -> int:
    with tempfile.TemporaryDirectory() as tmp:
        interpolation_errors(Path(tmp))
        table_ii(Path(tmp))
    return 0


if __name__ == "__main__":
    sys.exit(main())
