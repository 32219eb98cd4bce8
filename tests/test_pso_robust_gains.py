"""The committed PSO gain files at the deployed rate (1 kHz, the full 4 s trial):
the robustly tuned gains are stable over the whole ±30% range, the paper's are not."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from prosthesis_core.closed_loop import ClosedLoopSettings, simulate_batch
from prosthesis_core.controller import PAPER_GAINS
from prosthesis_core.gains_file import load_parameters
from tuner.pso import PSOOptions

CONFIG = Path(__file__).resolve().parents[1] / "ros2_ws" / "config"
SCALES = np.round(np.arange(0.7, 1.3001, 0.1), 2)  # 0.7, 0.8, ..., 1.3
DEPLOYED = ClosedLoopSettings(rate_hz=1000.0, duration_s=4.0)


def run_scales(gains, gait):
    return simulate_batch(np.tile(gains.as_vector(), (len(SCALES), 1)), SCALES, DEPLOYED, gait,
                          phi=gains.phi)


def test_robust_gains_never_diverge_from_minus_to_plus_30_percent(csu_gait):
    params = load_parameters(CONFIG / "pso_robust_gains.yaml")
    assert params.node["rate_hz"] == 1000.0
    batch = run_scales(params.gains, csu_gait)
    assert len(SCALES) == 7
    assert not batch.diverged.any(), dict(zip(SCALES.tolist(), batch.diverged_at.tolist(), strict=True))
    assert np.all(batch.cost < 9.0)


def test_papers_gains_diverge_at_minus_30_percent(csu_gait):
    batch = run_scales(PAPER_GAINS, csu_gait)
    assert batch.diverged[0] and batch.diverged_at[0] < 0.1
    assert not batch.diverged[SCALES == 1.0].any()


def test_nominally_tuned_gains_are_not_robust(csu_gait):
    """What docs/tuning.md reports: tuning on the nominal plant alone picks gains
    that diverge at 0.7, so robustness has to be in the objective."""
    params = load_parameters(CONFIG / "pso_nominal_gains.yaml")
    batch = run_scales(params.gains, csu_gait)
    assert batch.diverged[0]
    assert not batch.diverged[SCALES == 1.0].any()


def test_delay_tuned_gains_survive_commands_up_to_three_periods_late(csu_gait):
    """ros2_ws/config/delay_tolerant_gains.yaml (tuner pso --command-delay 0,1,2,3): stable
    at each delay over the 4 s trial; the paper's gains leave at one period."""
    params = load_parameters(CONFIG / "delay_tolerant_gains.yaml")
    assert params.node["rate_hz"] == 1000.0
    for delay in (0, 1, 2, 3):
        settings = replace(DEPLOYED, command_delay=delay)
        tuned = simulate_batch(params.gains.as_vector()[None], [1.0], settings, csu_gait,
                               phi=params.gains.phi)
        assert not tuned.diverged[0], delay
        assert tuned.cost[0] < 3.25  # below the paper's gains on time (3.27)
    paper = simulate_batch(PAPER_GAINS.as_vector()[None], [1.0], replace(DEPLOYED, command_delay=1), csu_gait)
    assert paper.diverged[0]


@pytest.mark.parametrize("name", ["pso_nominal_gains", "pso_robust_gains"])
def test_committed_gains_lie_in_the_papers_box(name):
    vector = load_parameters(CONFIG / f"{name}.yaml").gains.as_vector()
    options = PSOOptions()
    assert np.all(vector >= options.lower) and np.all(vector <= options.upper)
    history = np.genfromtxt(CONFIG / f"{name}_history.csv", delimiter=",", names=True)
    assert len(history) == 20 and np.all(np.diff(history["best_cost"]) <= 0)
    assert (CONFIG / f"{name}_convergence.png").stat().st_size > 0


@pytest.mark.parametrize("name", ["pso_nominal_gains", "pso_robust_gains", "delay_tolerant_gains"])
def test_committed_gains_parse_as_ros_parameters(name):
    """What controller_node --params-file gets: rcl's YAML parser sees the same gains."""
    from rclpy.parameter import parameter_dict_from_yaml_file

    path = CONFIG / f"{name}.yaml"
    ros = parameter_dict_from_yaml_file(str(path))
    gains = load_parameters(path).gains.to_dict()
    for key in ("Kd", "lambda", "mu", "phi"):
        assert list(ros[key].value.double_array_value) == gains[key]
    assert ros["rate_hz"].value.double_value == 1000.0
