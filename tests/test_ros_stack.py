"""All nodes in one process (private context, own domain): a 0.5 s lockstep trial must
equal the offline simulation sample for sample, and its bag Table II ``tuner evaluate``,
with the sim and the controller as separate nodes on topics and composed in one loop.

ROS domain ids 20–24 are this file's.
"""

from __future__ import annotations

import numpy as np
import pytest

from analysis.bag import open_bag
from analysis.trial import analyse
from prosthesis_core.closed_loop import ClosedLoopSettings, simulate
from stack_common import contract as c
from stack_common.compose import build_stack, spin_stack
from stack_contract.samples import command_from_cdr
from tests.ros_helpers import executor_for, ros_context

DURATION_S = 0.5


@pytest.fixture(scope="module", params=["topics", "composed"])
def lockstep_bag(tmp_path_factory, request):
    bag = tmp_path_factory.mktemp("stack") / "bag"
    composed = request.param == "composed"
    with ros_context(21 if composed else 20) as context:
        nodes = build_stack(context, mode="lockstep", duration_s=DURATION_S, bag=str(bag), loop=composed)
        with executor_for(context, *nodes.values()) as executor:
            code = spin_stack(executor, nodes, timeout_s=120)
            sim_summary = nodes["sim_node"].summary()
            controller_steps = nodes["controller_node"].session.controller.steps
    assert code == 0
    return bag, sim_summary, controller_steps


@pytest.fixture(scope="module")
def offline():
    return simulate(settings=ClosedLoopSettings(duration_s=DURATION_S))


@pytest.fixture(scope="module")
def analysed(lockstep_bag):
    return analyse(open_bag(lockstep_bag[0]), plot_points=None)


def test_lockstep_runs_every_sample_once(lockstep_bag, analysed):
    _, sim, controller_steps = lockstep_bag
    n = int(DURATION_S * 1000)
    assert sim["steps"] == n and controller_steps == n
    done = analysed.completeness
    assert (done.missing, done.incomplete, done.late, analysed.rejections.total) == (0, 0, 0, 0)
    assert np.rint(analysed.series["t"][:, 0] * 1000).astype(int).tolist() == list(range(n))
    for topic in (c.JOINT_STATES, c.GRF, c.CLOCK, c.CONTROLLER_STATE, c.COMMANDS):
        assert analysed.topic_counts[c.resolve(topic)] == n, topic
    assert analysed.topic_counts[c.resolve(c.REFERENCE)] >= n


def test_lockstep_trajectories_equal_the_offline_loop(lockstep_bag, analysed, offline):
    series = analysed.series
    np.testing.assert_array_equal(series["x"], offline.x)
    np.testing.assert_array_equal(series["ref"], offline.reference)
    np.testing.assert_array_equal(series["u"], offline.u)
    np.testing.assert_array_equal(series["grf"], offline.grf)
    for name in ("qr", "dqr", "s", "s_delta", "p_hat"):
        np.testing.assert_array_equal(series[name], getattr(offline, name), name)
    np.testing.assert_array_equal(series["t"][:, 0], offline.t)
    commands = [command_from_cdr(payload) for topic, _, payload in open_bag(lockstep_bag[0]).messages()
                if topic.name == c.resolve(c.COMMANDS)]
    np.testing.assert_array_equal(commands, offline.u)  # the commands, in arrival order


def test_bag_table_ii_equals_tuner_evaluate(analysed, offline):
    table = analysed.table
    ours = np.array([*table.rmse, *table.rmsu, table.cost_e, table.cost_u, table.cost])
    ref = offline.table
    theirs = np.array([*ref.rmse, *ref.rmsu, ref.cost_e, ref.cost_u, ref.cost])
    np.testing.assert_allclose(ours, theirs, rtol=1e-9, atol=0)
