"""Desired gait: the CSU derivation (data/gait/SOURCE.md), the Fourier reference, user CSVs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from prosthesis_core.gait import (
    CSU_FILE,
    CSU_HARMONICS,
    GaitFileError,
    fit_fourier,
    load_csu_strides,
    load_gait,
    load_gait_csv,
)

# --- CSU derivation ---------------------------------------------------------------


@pytest.fixture(scope="module")
def strides():
    return load_csu_strides()


def test_heel_strikes_match_source_md(strides):
    """SOURCE.md: 7.22, 8.42, 9.61 s, the first 100 Hz samples at or above 50 N.

    The core interpolates the crossing between samples, so it lies within the 10 ms before.
    """
    listed = np.array([7.22, 8.42, 9.61])
    assert strides.heel_strikes_s.shape == (3,)
    assert np.all(strides.heel_strikes_s <= listed + 1e-9)
    assert np.all(strides.heel_strikes_s > listed - 0.01)
    assert strides.stride_s == pytest.approx(1.195, abs=0.01)


def test_joint_angles_match_source_md(strides):
    q1, q2, q3 = strides.q.T
    # q1: hip vertical displacement, z down, about ±0.02 m (4 cm peak to peak)
    assert -0.025 < q1.min() < -0.015 and 0.015 < q1.max() < 0.025
    assert q1.max() - q1.min() == pytest.approx(0.04, abs=0.005)
    assert abs(q1.mean()) < 1e-12
    # q2: thigh from the forward horizontal, 1.156–1.728 rad over a stride
    assert q2.min() == pytest.approx(1.156, abs=0.01) and q2.max() == pytest.approx(1.728, abs=0.01)
    # q3: knee flexion, 0.06–1.14 rad
    assert q3.min() == pytest.approx(0.06, abs=0.01) and q3.max() == pytest.approx(1.14, abs=0.01)
    # q2 ≈ 1.17–1.18 rad at each heel strike
    for t_strike in strides.heel_strikes_s[:-1] - strides.heel_strikes_s[0]:
        assert 1.16 < np.interp(t_strike, strides.t, q2) < 1.19
    assert strides.t[0] >= 0 and strides.t[-1] < strides.heel_strikes_s[-1] - strides.heel_strikes_s[0]


def test_q1_is_hip_height_down_not_up(strides):
    """z points down: q1 is largest where the hip marker is lowest."""
    raw = np.genfromtxt(CSU_FILE, comments="%")
    t, hip_y = raw[:, 0] - strides.heel_strikes_s[0], raw[:, 4]  # RGTRO.PosY, up
    seen = np.isfinite(hip_y)
    hip_y = np.interp(strides.t, t[seen], hip_y[seen])
    assert np.corrcoef(hip_y, strides.q[:, 0])[0, 1] < -0.999


# --- Fourier reference --------------------------------------------------------------

FIT_RMS_BOUND = (1.5e-3, 0.01, 0.015)  # m, rad, rad; measured 1.2e-3, 0.0069, 0.0119


def test_csu_reference_fit_is_close(csu_gait, strides):
    assert csu_gait.harmonics == CSU_HARMONICS
    assert csu_gait.period_s == pytest.approx(strides.stride_s)
    assert np.all(np.array(csu_gait.fit_rms) < FIT_RMS_BOUND), csu_gait.fit_rms
    fitted = np.array([csu_gait.sample(t)[:3] for t in strides.t])
    np.testing.assert_allclose(np.sqrt(np.mean((fitted - strides.q) ** 2, axis=0)), csu_gait.fit_rms,
                               rtol=1e-9)
    # heel strike at t = 0: q2 in the SOURCE.md band
    assert 1.16 < csu_gait.sample(0.0)[1] < 1.19


def test_reference_is_periodic(csu_gait):
    period = csu_gait.period_s
    for t in np.linspace(0.0, period, 37):
        np.testing.assert_allclose(csu_gait.sample(t + period), csu_gait.sample(t), rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(csu_gait.sample(t + 3 * period), csu_gait.sample(t), rtol=1e-8, atol=1e-8)
    # and it really moves: a stride is not a constant
    assert np.ptp([csu_gait.sample(t)[1] for t in np.linspace(0, period, 50)]) > 0.4


def test_derivatives_match_finite_differences(csu_gait):
    """q̇d = d(qd)/dt and q̈d = d(q̇d)/dt, central differences, across the stride seam too."""
    h = 1e-5
    for t in np.linspace(-0.05, 2.5, 101):
        minus, mid, plus = (csu_gait.sample(t + d) for d in (-h, 0.0, h))
        np.testing.assert_allclose((plus[:3] - minus[:3]) / (2 * h), mid[3:6], rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose((plus[3:6] - minus[3:6]) / (2 * h), mid[6:9], rtol=1e-6, atol=1e-4)


def test_reference_continuous_at_the_seam(csu_gait):
    eps = 1e-9
    before, after = csu_gait.sample(csu_gait.period_s - eps), csu_gait.sample(csu_gait.period_s + eps)
    np.testing.assert_allclose(before, after, atol=1e-5)


def test_grid_equals_samples(csu_gait):
    grid = csu_gait.grid(2500, 1000.0)
    for k in (0, 1, 999, 1195, 2499):
        np.testing.assert_array_equal(grid[k], csu_gait.sample(k / 1000.0))


def test_fit_recovers_a_known_series():
    period, t = 1.3, np.linspace(0, 1.3, 130, endpoint=False)
    w = 2 * math.pi / period
    q = np.stack([0.01 * np.sin(w * t), 1.4 + 0.2 * np.cos(w * t) - 0.05 * np.sin(3 * w * t),
                  0.5 + 0.4 * np.cos(2 * w * t + 0.3)], axis=1)
    ref = fit_fourier(t, q, period, 4, "synthetic")
    assert max(ref.fit_rms) < 1e-12
    np.testing.assert_allclose(ref.cos_coeffs[1, :2], [1.4, 0.2], atol=1e-12)
    np.testing.assert_allclose(ref.sin_coeffs[1, 3], -0.05, atol=1e-12)
    tt = 0.377
    np.testing.assert_allclose(ref.sample(tt)[3], 0.01 * w * math.cos(w * tt), rtol=1e-10)
    np.testing.assert_allclose(ref.sample(tt)[8], -0.4 * (2 * w) ** 2 * math.cos(2 * w * tt + 0.3), rtol=1e-9)


# --- user CSV files -----------------------------------------------------------------

def write_csv(path, header, rows):
    lines = [",".join(header)] + [",".join(str(v) for v in row) for row in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


def loop_rows(n=40, period=1.0, with_dq=False, with_ddq=False):
    """One loop of a smooth gait, n samples over [0, period)."""
    w = 2 * math.pi / period
    rows = []
    for k in range(n):
        t = k * period / n
        q = [0.01 * math.sin(w * t), 1.4 + 0.2 * math.cos(w * t), 0.6 - 0.5 * math.cos(w * t)]
        dq = [0.01 * w * math.cos(w * t), -0.2 * w * math.sin(w * t), 0.5 * w * math.sin(w * t)]
        ddq = [-0.01 * w * w * math.sin(w * t), -0.2 * w * w * math.cos(w * t), 0.5 * w * w * math.cos(w * t)]
        rows.append([round(t, 6)] + q + (dq if with_dq else []) + (ddq if with_ddq else []))
    return rows


HEADER = ["t", "q1", "q2", "q3"]
DQ = ["dq1", "dq2", "dq3"]
DDQ = ["ddq1", "ddq2", "ddq3"]


@pytest.mark.parametrize(("with_dq", "with_ddq"), [(False, False), (True, False), (True, True)])
def test_good_csv_loads_and_loops(tmp_path, with_dq, with_ddq):
    header = HEADER + (DQ if with_dq else []) + (DDQ if with_ddq else [])
    rows = loop_rows(with_dq=with_dq, with_ddq=with_ddq)
    path = write_csv(tmp_path / "lab.csv", header, rows)
    ref = load_gait_csv(path)
    assert ref.period_s == pytest.approx(1.0)
    assert str(path) in ref.source
    assert max(ref.fit_rms) < 1e-9
    for row in rows[::7]:
        t = row[0]
        for loop in (0, 1, 5):  # looped past the file's end
            np.testing.assert_allclose(ref.sample(t + loop)[:3], row[1:4], atol=1e-6)
    w = 2 * math.pi
    np.testing.assert_allclose(ref.sample(0.25)[4], -0.2 * w, rtol=1e-5)
    assert load_gait(path).period_s == ref.period_s


def test_csv_time_offset_and_bom_are_accepted(tmp_path):
    rows = [[r[0] + 12.5] + r[1:] for r in loop_rows()]
    path = tmp_path / "offset.csv"
    write_csv(path, HEADER, rows)
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    ref = load_gait_csv(path)
    np.testing.assert_allclose(ref.sample(0.0)[:3], rows[0][1:4], atol=1e-6)


def bad_file_cases():
    good = loop_rows(n=20)
    nan_rows = [list(r) for r in good]
    nan_rows[6][2] = "nan"
    text_rows = [list(r) for r in good]
    text_rows[3][3] = "abc"
    back_rows = [list(r) for r in good]
    back_rows[9][0] = back_rows[8][0]  # repeated time at data row 10 = file row 11
    short = [list(r) for r in good[:9]]
    dq_rows = loop_rows(n=20, with_dq=True, with_ddq=True)
    return {
        # name: (header, rows, column, row) — row None where no single row is at fault
        "missing column": (["t", "q1", "q3"], [[r[0], r[1], r[3]] for r in good], "q2", 1),
        "NaN": (HEADER, nan_rows, "q2", 8),
        "not a number": (HEADER, text_rows, "q3", 5),
        "non-increasing time": (HEADER, back_rows, "t", 11),
        "fewer than 10 rows": (HEADER, short, None, None),
        "unknown column": (HEADER + ["q4"], [r + [0.0] for r in good], "q4", 1),
        "ddq without dq": (HEADER + DDQ, [r[:4] + r[7:] for r in dq_rows], "ddq", 1),
        "partial dq": (HEADER + ["dq1", "dq2"], [r[:6] for r in dq_rows], "dq3", 1),
        "repeated column": (HEADER + ["q1"], [r + [0.0] for r in good], "q1", 1),
    }


@pytest.mark.parametrize("case", list(bad_file_cases()))
def test_bad_csv_names_file_column_and_row(tmp_path, case):
    header, rows, column, row = bad_file_cases()[case]
    path = write_csv(tmp_path / "bad.csv", header, rows)
    with pytest.raises(GaitFileError) as info:
        load_gait_csv(path)
    message = str(info.value)
    assert str(path) in message
    if column is not None:
        assert column in message
    if row is not None:
        assert f"row {row}" in message
    if case == "fewer than 10 rows":
        assert "9" in message and "10" in message


def test_ragged_row_and_missing_file(tmp_path):
    rows = [list(r) for r in loop_rows(n=12)]
    rows[4] = rows[4][:3]
    path = write_csv(tmp_path / "ragged.csv", HEADER, rows)
    with pytest.raises(GaitFileError, match="row 6"):
        load_gait_csv(path)
    with pytest.raises(GaitFileError, match="nowhere.csv"):
        load_gait_csv(tmp_path / "nowhere.csv")
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    with pytest.raises(GaitFileError, match="empty.csv"):
        load_gait_csv(empty)
