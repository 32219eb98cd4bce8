"""Desired gait: the CSU derivation (data/gait/SOURCE.md), the Fourier reference, and a user's
file followed as given or looped, by the rules of prosthesis_core.gait and gait_file."""

from __future__ import annotations

import math

import numpy as np
import pytest

from prosthesis_core.gait import (
    CSU_FILE,
    CSU_HARMONICS,
    LOOP_BAND_HZ,
    RESIDUAL_TOLERANCE,
    FourierGait,
    GaitFileError,
    SampledGait,
    fit_fourier,
    load_csu_strides,
    load_gait,
    read_gait_csv,
    seam_jump,
)
from prosthesis_core.gait_file import MAX_STEP_S
from tests.gait_files import (
    BAD_FILE_CASES,
    HEADER,
    STRIDE_HZ,
    bad_files,
    smooth,
    smooth_max,
    write_function,
    write_gait,
    write_rows,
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


# --- a file followed as given ---------------------------------------------------------------

# |e^(d)| <= C * h^(p - d) * max|q^(p)| between samples, h the largest time step, p the order
# of the interpolation (4: q alone, C2 cubic spline; 5: q and dq; 6: q, dq and ddq, quintic
# Hermite). The q-only constants include the not-a-knot end intervals; h^6/46080 is the
# Hermite remainder (h/2)^6 / 6!. Round-off adds ~1e-15 at 1 kHz.
ERROR_BOUNDS = {"q": (4, (1 / 24, 1 / 4, 1.0)), "q,dq": (5, (1 / 100, 1 / 20, 1 / 2)),
                "q,dq,ddq": (6, (1 / 46080, 1 / 1000, 1 / 200))}
ROUND_OFF = (1e-13, 1e-10, 1e-7)  # q, q̇, q̈ (the coefficients divide by h^3 … h^5)


def strides_file(tmp_path, rate, columns, strides=3.6, jitter=0.0, seed=0):
    """``strides`` strides of the known function at ``rate``, times optionally jittered."""
    t = np.arange(int(round(strides / STRIDE_HZ * rate)) + 1) / rate
    if jitter:
        t[1:-1] += np.random.default_rng(seed).uniform(-jitter, jitter, len(t) - 2) / rate
    return write_function(tmp_path / f"walk_{rate}_{columns.replace(',', '_')}.csv", t, columns), t


@pytest.mark.parametrize("rate", [1000, 100])
@pytest.mark.parametrize("columns", ["q", "q,dq", "q,dq,ddq"])
def test_a_file_covering_the_run_is_followed_as_given(tmp_path, rate, columns):
    """Equal to the file at its samples, within the stated bound of the function between them."""
    path, t = strides_file(tmp_path, rate, columns)
    gait = load_gait(path, last_sample_s=3.999)
    assert isinstance(gait, SampledGait) and not gait.provenance.looped
    at = gait.at(t)
    np.testing.assert_allclose(at[:, :3], smooth(t), rtol=0, atol=1e-9)
    if "dq" in columns:
        np.testing.assert_allclose(at[:, 3:6], smooth(t, 1), rtol=0, atol=1e-9)
    if "ddq" in columns:
        np.testing.assert_allclose(at[:, 6:9], smooth(t, 2), rtol=0, atol=1e-9)
    order, constants = ERROR_BOUNDS[columns]
    h = float(np.max(np.diff(t)))
    between = np.linspace(0.0, t[-1], 300_001)
    got = gait.at(between)
    for d in range(3):
        error = np.abs(got[:, 3 * d:3 * d + 3] - smooth(between, d)).max(axis=0)
        bound = constants[d] * h ** (order - d) * smooth_max(order) + ROUND_OFF[d]
        assert np.all(error <= bound), (d, error, bound)
    assert max(gait.provenance.residual_max) <= 1e-9


@pytest.mark.parametrize("columns", ["q", "q,dq,ddq"])
def test_uneven_time_steps_are_used_as_they_are(tmp_path, columns):
    path, t = strides_file(tmp_path, 1000, columns, jitter=0.3)
    assert np.ptp(np.diff(t)) > 5e-4  # steps from 0.4 to 1.6 ms
    gait = load_gait(path, last_sample_s=3.999)
    np.testing.assert_allclose(gait.at(t)[:, :3], smooth(t), rtol=0, atol=1e-9)
    order, constants = ERROR_BOUNDS[columns]
    between = np.linspace(0.0, t[-1], 100_001)
    error = np.abs(gait.at(between)[:, :3] - smooth(between)).max(axis=0)
    assert np.all(error <= constants[0] * np.max(np.diff(t)) ** order * smooth_max(order) + 1e-13)


@pytest.mark.parametrize("columns", ["q", "q,dq", "q,dq,ddq"])
def test_followed_reference_is_c2_across_the_samples(tmp_path, columns):
    path, _ = strides_file(tmp_path, 100, columns, strides=1.0)
    gait = load_gait(path, last_sample_s=1.0)
    knots, c = gait.knots, gait.coeffs
    h = np.diff(knots)[:-1, None]
    powers = np.arange(6)
    left = np.einsum("ijp,ip->ij", c[:-1], h ** powers)  # each interval's end
    slope = np.einsum("ijp,ip->ij", c[:-1, :, 1:], powers[1:] * h ** powers[:-1])
    curve = np.einsum("ijp,ip->ij", c[:-1, :, 2:], (powers[2:] * powers[1:-1]) * h ** powers[:-2])
    np.testing.assert_allclose(left, c[1:, :, 0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(slope, c[1:, :, 1], rtol=0, atol=1e-9)
    np.testing.assert_allclose(curve, 2 * c[1:, :, 2], rtol=0, atol=1e-6)


def test_followed_grid_equals_samples_and_ends_with_the_file(tmp_path):
    path, t = strides_file(tmp_path, 1000, "q,dq", strides=1.0)
    gait = load_gait(path, last_sample_s=1.0)
    grid = gait.grid(1000, 1000.0)
    for k in (0, 1, 499, 999):
        np.testing.assert_array_equal(grid[k], gait.sample(k / 1000.0))
    assert gait.last_sample(1000.0) == len(t) - 1
    assert gait.last_sample(300.0) == int(t[-1] * 300)
    with pytest.raises(ValueError, match="outside the gait file"):
        gait.sample(t[-1] + 1e-3)
    with pytest.raises(ValueError, match="outside the gait file"):
        gait.grid(len(t) + 1, 1000.0)


def test_provenance_names_file_samples_span_and_method(tmp_path):
    path, t = strides_file(tmp_path, 1000, "q,dq,ddq")
    p = load_gait(path, last_sample_s=3.999).provenance
    assert (p.file, p.samples, p.looped, p.period_s, p.columns) == (str(path), len(t), False, None,
                                                                    "q, dq, ddq")
    assert p.span_s == pytest.approx(t[-1]) and p.sample_rate_hz == pytest.approx(1000.0)
    assert "quintic Hermite" in p.interpolation and "covers the run" in p.why
    text = p.describe()
    for word in (str(path), f"{len(t)} samples", "followed as given", "residual"):
        assert word in text
    assert set(p.to_dict()) == {"file", "samples", "span_s", "sample_rate_hz", "columns", "looped",
                                "period_s", "why", "interpolation", "harmonics", "residual_rms",
                                "residual_max"}


# --- a file looped ----------------------------------------------------------------------------

def one_loop(csu_gait, rate):
    n = int(round(csu_gait.period_s * rate))
    return np.arange(n) * (csu_gait.period_s / n)


@pytest.mark.parametrize("rate", [1000, 100])
@pytest.mark.parametrize("columns", ["q", "q,dq,ddq"])
def test_a_file_shorter_than_the_run_is_looped_as_one_loop(tmp_path, csu_gait, rate, columns):
    """One stride of the bundled gait as a file: looped, every harmonic up to 20 Hz, the same gait."""
    t = one_loop(csu_gait, rate)
    path = write_gait(tmp_path / "stride.csv", csu_gait, t, columns)
    gait = load_gait(path, last_sample_s=3.999)
    assert isinstance(gait, FourierGait) and gait.provenance.looped
    assert gait.period_s == pytest.approx(csu_gait.period_s, rel=1e-12)
    assert gait.harmonics == int(LOOP_BAND_HZ * csu_gait.period_s) == 23
    assert "shorter than the run" in gait.provenance.why
    assert max(gait.provenance.residual_rms) < 1e-9
    ts = np.linspace(0, 4, 4001)
    np.testing.assert_allclose(gait.at(ts), csu_gait.at(ts), rtol=0, atol=1e-9)


def lab_walk(tmp_path, csu_gait, columns="q,dq,ddq"):
    """4.5 s of the bundled gait at 1 kHz (3.76 strides), as a lab recording would be."""
    return write_gait(tmp_path / "walk.csv", csu_gait, np.arange(4501) / 1000.0, columns)


def test_a_short_file_that_does_not_close_is_refused_naming_the_jump(tmp_path, csu_gait):
    path = lab_walk(tmp_path, csu_gait)
    with pytest.raises(GaitFileError) as info:
        load_gait(path, last_sample_s=9.999)
    message = str(info.value)
    assert "\n" not in message and str(path) in message
    assert "does not close on itself" in message and "q3 jumps by" in message and "dq3 by" in message
    assert "--gait-period" in message and "whole strides" in message
    knee = float(message.split("q3 jumps by ")[1].split(" mrad")[0]) / 1e3
    assert knee == pytest.approx(csu_gait.sample(0.0)[2] - csu_gait.sample(4.501)[2], rel=0.02)


def test_the_same_file_with_its_stride_period_is_looped(tmp_path, csu_gait):
    path = lab_walk(tmp_path, csu_gait)
    gait = load_gait(path, period_s=csu_gait.period_s, last_sample_s=9.999)
    assert gait.provenance.looped and gait.provenance.why == "the gait period given"
    assert gait.period_s == csu_gait.period_s and max(gait.provenance.residual_rms) < 1e-9
    ts = np.linspace(0, 10, 1001)
    np.testing.assert_allclose(gait.at(ts), csu_gait.at(ts), rtol=0, atol=1e-8)
    covering = load_gait(path, last_sample_s=3.999)  # without a period and a 4 s run: as given
    assert not covering.provenance.looped


@pytest.mark.parametrize(("period", "words"), [
    (5.0, "longer than the file"),
    (0.1, "shorter than 0.2 s"),
])
def test_a_gait_period_the_file_cannot_hold_is_refused(tmp_path, csu_gait, period, words):
    with pytest.raises(GaitFileError, match=words):
        load_gait(lab_walk(tmp_path, csu_gait, "q"), period_s=period)


def test_a_gait_period_needs_a_file():
    with pytest.raises(GaitFileError, match="needs a gait file"):
        load_gait(None, period_s=1.2)


def test_a_gait_period_over_strides_that_differ_is_refused_naming_the_residual(tmp_path, strides):
    """The CSU recording's own two strides, as measured: they differ by more than the tolerance."""
    path = write_rows(tmp_path / "two_strides.csv", HEADER,
                      [[repr(float(x)) for x in [t, *q]] for t, q in zip(strides.t, strides.q, strict=True)])
    with pytest.raises(GaitFileError, match="RMS residual of q1 1.14 mm .* q2 6.58 mrad .* q3 10.6 mrad"):
        load_gait(path, period_s=strides.stride_s)


@pytest.mark.parametrize(("noise", "refused"), [(3e-3, True), (3e-4, False)])
def test_a_noisy_loop_is_refused_above_the_residual_tolerance(tmp_path, csu_gait, noise, refused):
    t = one_loop(csu_gait, 1000)
    path = write_gait(tmp_path / "noisy.csv", csu_gait, t, noise=noise, seed=3)
    if not refused:
        gait = load_gait(path, last_sample_s=3.999)
        rms = np.array(gait.provenance.residual_rms)
        assert np.all(rms < RESIDUAL_TOLERANCE) and np.all(rms > 0.5 * noise)  # reported, not hidden
        return
    with pytest.raises(GaitFileError) as info:
        load_gait(path, last_sample_s=3.999)
    message = str(info.value)
    assert "RMS residual of q1" in message and "q2" in message and "q3" in message
    for joint, unit in ((1, "mrad"), (2, "mrad")):
        named = float(message.split(f"q{joint + 1} ")[-1].split(f" {unit}")[0])
        assert named == pytest.approx(noise * 1e3, rel=0.15)


@pytest.mark.parametrize("rate", [1000, 100, 50])
def test_a_clean_loop_closes_at_any_accepted_rate(tmp_path, csu_gait, rate):
    """The seam's jump is the part of the file no smooth loop can hold: zero for a loop that
    closes, down to the coarsest rate accepted."""
    t = one_loop(csu_gait, rate)
    gait = load_gait(write_gait(tmp_path / "loop.csv", csu_gait, t, "q,dq"), last_sample_s=9.0)
    assert gait.provenance.looped
    samples = read_gait_csv(tmp_path / "loop.csv")
    for values in (samples.q, samples.dq):
        assert np.all(np.abs(seam_jump(samples.t, values, gait.period_s, gait.harmonics)) < 1e-9)


def test_the_jump_named_is_the_files(csu_gait):
    """4.5 s of the bundled gait as one 4.501 s loop: the jump is qd(0) − qd(4.501)."""
    t = np.arange(4501) / 1000.0
    r = csu_gait.at(t)
    jump = seam_jump(t, r[:, :3], 4.501, 90)
    expected = csu_gait.sample(0.0)[:3] - csu_gait.sample(4.501)[:3]
    np.testing.assert_allclose(jump, expected, rtol=0.02, atol=1e-3)


def test_a_file_without_end_of_run_is_looped(tmp_path, csu_gait):
    """A run without end (duration 0) is longer than any file: a whole loop is looped, a walk refused."""
    t = one_loop(csu_gait, 1000)
    assert load_gait(write_gait(tmp_path / "loop.csv", csu_gait, t)).provenance.looped
    with pytest.raises(GaitFileError, match="a run without end"):
        load_gait(lab_walk(tmp_path, csu_gait))


# --- files refused ----------------------------------------------------------------------------

@pytest.mark.parametrize("case", BAD_FILE_CASES)
def test_bad_file_is_refused_naming_file_row_column_and_value(tmp_path, case):
    path, words = bad_files(tmp_path)[case]
    with pytest.raises(GaitFileError) as info:
        load_gait(path, last_sample_s=0.5)
    message = str(info.value)
    assert "\n" not in message
    for word in [str(path), *words]:
        assert word in message, (word, message)


def test_header_rules(tmp_path):
    rows = [[repr(float(k) / 100), "0.0", "1.4", "0.5"] for k in range(20)]
    cases = {
        "unknown column": (HEADER + ["q4"], [r + ["0"] for r in rows], "q4"),
        "ddq without dq": (HEADER + ["ddq1", "ddq2", "ddq3"], [r + ["0"] * 3 for r in rows], "need dq1"),
        "partial dq": (HEADER + ["dq1", "dq2"], [r + ["0"] * 2 for r in rows], "'dq3' missing"),
        "repeated column": (HEADER + ["q1"], [r + ["0"] for r in rows], "more than once"),
    }
    for name, (header, table, words) in cases.items():
        path = write_rows(tmp_path / f"{name.replace(' ', '_')}.csv", header, table)
        with pytest.raises(GaitFileError, match=words):
            load_gait(path)


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(GaitFileError, match="nowhere.csv: no such file"):
        load_gait(tmp_path / "nowhere.csv")
    with pytest.raises(GaitFileError, match="not a regular file"):
        load_gait(tmp_path)


def test_time_offset_and_bom_are_accepted(tmp_path):
    t = np.arange(1200) / 1000.0
    path = write_function(tmp_path / "offset.csv", t + 12.5)
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    gait = load_gait(path, last_sample_s=1.0)
    np.testing.assert_allclose(gait.sample(0.0)[:3], smooth(t + 12.5)[0], rtol=0, atol=1e-12)


def test_fifty_hertz_is_the_coarsest_file_accepted(tmp_path):
    t = np.arange(201) * 0.02
    assert not load_gait(write_function(tmp_path / "50hz.csv", t), last_sample_s=3.99).provenance.looped
    assert np.max(np.diff(t)) <= MAX_STEP_S * (1 + 1e-9)
