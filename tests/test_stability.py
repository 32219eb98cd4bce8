"""The sampled-data margin of prosthesis_core.stability explains the 1 kHz divergence."""

import numpy as np
import pytest

from prosthesis_core.closed_loop import ClosedLoopSettings, simulate
from prosthesis_core.controller import PAPER_GAINS
from prosthesis_core.gait import csu_gait
from prosthesis_core.params import LegParams
from prosthesis_core.stability import sampled_loop_gain, worst_sampled_loop_gain


@pytest.fixture(scope="module")
def gait_positions():
    gait = csu_gait()
    return gait.grid(int(gait.period_s * 1000), 1000.0)[::4, :3]


@pytest.mark.parametrize("scale", [0.7, 0.75, 0.8, 1.0, 1.3])
def test_margin_predicts_divergence_of_paper_gains_at_1khz(scale, gait_positions):
    gain = worst_sampled_loop_gain(PAPER_GAINS, LegParams().scaled(scale), LegParams(),
                                   gait_positions, 1e-3)
    result = simulate(PAPER_GAINS, ClosedLoopSettings(scale=scale, duration_s=1.0))
    assert result.diverged == (gain > 2.0), (scale, gain, result.diverged_at)


def test_margin_scales_with_the_period(gait_positions):
    plant, model = LegParams().scaled(0.7), LegParams()
    q = gait_positions[0]
    at_1khz = sampled_loop_gain(PAPER_GAINS, plant, model, q, 1e-3)
    at_10khz = sampled_loop_gain(PAPER_GAINS, plant, model, q, 1e-4)
    assert at_10khz == pytest.approx(at_1khz / 10.0, rel=1e-12)


def test_lighter_plant_has_the_smaller_margin(gait_positions):
    gains = [worst_sampled_loop_gain(PAPER_GAINS, LegParams().scaled(s), LegParams(),
                                     gait_positions, 1e-3) for s in (0.7, 1.0, 1.3)]
    assert np.all(np.diff(gains) < 0)
