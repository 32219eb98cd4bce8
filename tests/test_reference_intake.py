"""The standalone controller takes from /reference what a state needs, not the whole
look-ahead: the reference node publishes 500 samples ahead as it starts, and taking them
all on the first state (or on one watchdog tick) held the executor while the realtime
loop's first states went by unanswered.

ROS domain id 172 is this file's.
"""

from __future__ import annotations

import threading

from rclpy.duration import Duration
from rclpy.parameter import Parameter

from controller_node.node import REFERENCE_BATCH, REFERENCE_PIECE, ControllerNode
from stack_common.handover import NO_BEAT, CommandBeat, in_pieces
from tests.ros_helpers import FakePlant, executor_for, ros_context, spin_until
from tests.waiting import wait_for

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


def test_composed_the_timers_take_runs_a_piece_per_beat_and_ends_when_nothing_waits():
    with ros_context(172) as context:
        controller = ControllerNode(composed=True, context=context, parameter_overrides=[
            Parameter("watchdog_period_s", value=1.0)])  # its timer spins only before the references go out
        plant = FakePlant(context)
        with executor_for(context, controller, plant) as executor:
            assert spin_until(executor, lambda: plant.pub_ref.get_subscription_count() == 1)
            plant.references(0, 2 * REFERENCE_BATCH + 2)
            assert plant.pub_ref.wait_for_all_acked(Duration(seconds=10.0))
            window = controller.references

            in_pieces(NO_BEAT, controller._reference_intake())  # no loop: the whole batch at once
            assert window.received == REFERENCE_BATCH

            beat = CommandBeat(10.0)  # the loop's beat; its bound (20 s) never what ends a wait
            beat.beat()
            intake = threading.Thread(target=lambda: in_pieces(beat, controller._reference_intake()))
            intake.start()
            pieces = -(-REFERENCE_BATCH // REFERENCE_PIECE)
            for piece in range(1, pieces + 1):
                assert wait_for(lambda: beat._waiting == 1)  # for the beat, the piece not taken yet
                assert window.received == REFERENCE_BATCH + (piece - 1) * REFERENCE_PIECE
                beat.beat()
                assert wait_for(lambda p=piece: window.received
                                == REFERENCE_BATCH + min(p * REFERENCE_PIECE, REFERENCE_BATCH))
            intake.join(timeout=10.0)  # the batch's last piece ends it: no wait after it
            assert not intake.is_alive() and beat.waited == pieces

            waited = beat.waited
            intake = threading.Thread(target=lambda: in_pieces(beat, controller._reference_intake()))
            intake.start()
            assert wait_for(lambda: beat._waiting == 1)
            beat.beat()
            intake.join(timeout=10.0)  # the last three: one short piece, and no wait for a second
            assert not intake.is_alive() and window.received == 2 * REFERENCE_BATCH + 3
            assert beat.waited == waited + 1
