"""The standalone controller takes from /reference what a state needs, not the whole
look-ahead: the reference node publishes 500 samples ahead as it starts, and taking them
all on the first state (or on one watchdog tick) held the executor while the realtime
loop's first states went by unanswered.

ROS domain id 172 is this file's.
"""

from __future__ import annotations

from rclpy.duration import Duration
from rclpy.parameter import Parameter

from controller_node.node import REFERENCE_BATCH, ControllerNode
from tests.ros_helpers import FakePlant, executor_for, ros_context, spin_until

LOOKAHEAD = 500


def test_a_state_takes_its_own_reference_and_the_watchdog_a_batch():
    with ros_context(172) as context:
        # The watchdog (which also takes references) once a second: the test decides when
        # references are taken.
        controller = ControllerNode(context=context, parameter_overrides=[
            Parameter("watchdog_period_s", value=1.0), Parameter("state_timeout_s", value=10.0),
            Parameter("reference_timeout_s", value=10.0)])
        plant = FakePlant(context)
        with executor_for(context, controller, plant) as executor:
            assert spin_until(executor, lambda: plant.matched_with(controller))
            plant.references(0, LOOKAHEAD - 1)
            assert plant.pub_ref.wait_for_all_acked(Duration(seconds=10.0))  # all in the reader's history

            plant.state(0)
            assert spin_until(executor, lambda: len(plant.commands) == 1)
            # Sample 0's own reference, and at most one watchdog batch if its tick came.
            assert len(controller.session.references) <= REFERENCE_BATCH

            before = len(controller.session.references)
            controller._take_references()  # what the watchdog's tick does
            assert len(controller.session.references) == before + REFERENCE_BATCH

            # A state whose reference is beyond what was taken takes as many as it needs:
            # none is lost, the state is answered.
            far = LOOKAHEAD - 1
            plant.state(far)
            assert spin_until(executor, lambda: len(plant.commands) == 2)
            assert controller.session.last_answered == far
            assert controller.counters.reference_rejects.total == 0
