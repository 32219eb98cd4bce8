"""The stack's timing rules that need no middleware: /clock decimation, the first
sample's wait for its inputs, the reference node's burst limit."""

from __future__ import annotations

import numpy as np
import pytest

from controller_node.session import MISSING_REFERENCE, ControllerSession
from prosthesis_core.gains_file import ControllerParameters
from reference_node.node import REFERENCE_DEFAULTS, ReferenceConfig
from sim_node.node import SIM_DEFAULTS, SimConfig
from stack_common.conversions import GrfSample, JointSample, ReferenceSample
from stack_common.plant_endpoints import publishes_clock


def test_clock_carries_every_nth_sample_and_the_last():
    sent = [k for k in range(25) if publishes_clock(k, 10, n_samples=25)]
    assert sent == [0, 10, 20, 24]
    assert [k for k in range(5) if publishes_clock(k, 1)] == [0, 1, 2, 3, 4]


@pytest.mark.parametrize("bad", [0, -3, 2.5, True, "10"])
def test_clock_every_must_be_a_positive_integer(bad):
    with pytest.raises(ValueError, match="clock_every"):
        SimConfig({**SIM_DEFAULTS, "clock_every": bad})


def test_sim_config_clocks_its_last_published_sample():
    cfg = SimConfig({**SIM_DEFAULTS, "duration_s": 0.5, "clock_every": 10})
    assert (cfg.n_samples, cfg.clock_every) == (500, 10)
    assert publishes_clock(499, cfg.clock_every, cfg.n_samples)  # the last sample, 499


@pytest.mark.parametrize("bad", [0, -1, 1.5, True])
def test_reference_max_burst_must_be_a_positive_integer(bad):
    with pytest.raises(ValueError, match="max_burst"):
        ReferenceConfig({**REFERENCE_DEFAULTS, "max_burst": bad})


def _state(k: int) -> JointSample:
    return JointSample(k, k * 1_000_000, np.zeros(3), np.zeros(3), None)


def test_first_sample_waits_startup_timeout_later_samples_reference_timeout():
    session = ControllerSession(ControllerParameters())
    reference_timeout = session.params.node["reference_timeout_s"]
    session.startup_timeout_s = 10 * reference_timeout
    session.on_grf(GrfSample(0, 0, 0.0, 0.0), now=0.0)
    assert session.on_state(_state(0), now=0.0) == (None, [])  # no reference yet
    answer, rejected, _ = session.watchdog(now=2 * reference_timeout)
    assert answer is None and rejected == []  # still coming up: keep waiting
    session.on_reference(ReferenceSample(0, np.zeros(9)), now=3 * reference_timeout)
    answer = session.try_step(now=3 * reference_timeout)
    assert answer is not None and answer.stepped and answer.k == 0
    # Once running, a state without its reference is dropped after reference_timeout_s.
    session.on_grf(GrfSample(1, 1_000_000, 0.0, 0.0), now=4 * reference_timeout)
    t1 = 4 * reference_timeout
    assert session.on_state(_state(1), now=t1) == (None, [])
    answer, rejected, message = session.watchdog(now=t1 + 1.5 * reference_timeout)
    assert answer is not None and np.all(answer.effort == 0.0) and answer.k == 1
    assert [reason for reason, _ in rejected] == [MISSING_REFERENCE] and "unanswerable" in message


def test_first_sample_is_dropped_after_startup_timeout():
    session = ControllerSession(ControllerParameters())
    session.startup_timeout_s = 0.5
    session.on_grf(GrfSample(0, 0, 0.0, 0.0), now=0.0)
    session.on_state(_state(0), now=0.0)
    answer, rejected, _ = session.watchdog(now=0.6)
    assert answer is not None and answer.k == 0 and [r for r, _ in rejected] == [MISSING_REFERENCE]
