"""stack_common.diagnostics.LatencyStats: a histogram whose percentiles are numpy's exact
ones to within the bin width (1 µs below 5 ms, 10 µs below 50 ms, 1 ms below 10 s), with
the exact maximum, however many samples a run adds; and SentStates, which pairs a plant's
published states with the answers /controller/state names."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stack_common.diagnostics import LatencyStats, SentStates


def bin_width_us(value_us: float) -> float:
    return 1.0 if value_us < 5_000 else 10.0 if value_us < 50_000 else 1_000.0


@pytest.mark.parametrize("median_s", [300e-6, 12e-3, 0.4])
def test_percentiles_match_the_exact_ones_within_a_bin(median_s):
    samples = np.random.default_rng(7).lognormal(math.log(median_s), 0.5, 20_000)
    stats = LatencyStats()
    for value in samples:
        stats.add(float(value))
    got = stats.percentiles_us()
    exact_p50, exact_p99 = np.percentile(samples * 1e6, [50.0, 99.0])
    assert abs(got["p50_us"] - exact_p50) <= bin_width_us(exact_p50)
    assert abs(got["p99_us"] - exact_p99) <= bin_width_us(exact_p99)
    assert got["max_us"] == pytest.approx(samples.max() * 1e6)
    assert len(stats) == samples.size


def test_edges_overflow_and_empty():
    stats = LatencyStats()
    assert all(math.isnan(v) for v in stats.percentiles_us().values())
    for seconds in (0.0, -1e-6, 4.9995e-3, 5e-3, 0.05, 20.0):  # 20 s: the overflow bin
        stats.add(seconds)
    got = stats.percentiles_us()
    assert got["max_us"] == pytest.approx(20e6)
    assert got["p99_us"] <= got["max_us"]
    assert stats.values("latency")["latency_max_us"] == "20000000.0"


def test_sent_states_pair_each_answer_with_its_state_and_retire_older_ones():
    sent = SentStates(cap=8)
    for k in range(5):
        sent.published(k, 10.0 + k)
    assert sent.answered(2, 12.25) == pytest.approx(0.25)
    assert sent.answered(1, 12.5) is None  # retired by the answer to 2 (answers come in order)
    assert sent.answered(3, 12.9) is None  # the newest command is older than state 3
    assert sent.answered(7, 20.0) is None  # never published here
    assert sent.answered(4, 20.0) is None  # retired by the answer to 7


def test_sent_states_stay_bounded_while_nothing_answers():
    sent = SentStates(cap=8)
    for k in range(100):
        sent.published(k, float(k))
    assert sent.answered(0, 1000.0) is None  # the oldest went when the cap was passed
    assert sent.answered(99, 99.5) == pytest.approx(0.5)
