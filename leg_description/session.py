"""What leg_description does with each joint state, as a pure object (no rclpy).

robot_state_publisher's behaviour: the moving joints' transforms are stamped with the
joint state's own stamp and published at most ``publish_frequency`` times per second of
that stamp's time (sim time in a trial, so the rate is the same however fast lockstep
runs); a stamp that goes back (a restarted plant, a replayed bag) starts the count anew
instead of silencing /tf until time catches up.
"""

from __future__ import annotations

import math

from stack_contract.names import JOINT_NAMES

from .kinematics import JointTree, Transform, UrdfError


class DescriptionSession:
    def __init__(self, urdf_xml: str, publish_frequency_hz: float) -> None:
        if not (isinstance(publish_frequency_hz, (int, float)) and math.isfinite(publish_frequency_hz)
                and publish_frequency_hz > 0):
            raise ValueError(f"publish_frequency must be a finite number of Hz > 0, "
                             f"got {publish_frequency_hz!r}")
        self.tree = JointTree(urdf_xml)
        if self.tree.moving_names != JOINT_NAMES:
            raise UrdfError(f"robot description's moving joints are {list(self.tree.moving_names)}; the "
                            f"stack's /joint_states has {list(JOINT_NAMES)} (in that order)")
        self.urdf_xml = urdf_xml
        self.period_ns = int(round(1e9 / publish_frequency_hz))
        self._last_ns: int | None = None
        self.published = 0
        self.skipped = 0

    def static_transforms(self) -> list[Transform]:
        return self.tree.static_transforms()

    def on_joint_state(self, stamp_ns: int, q) -> list[Transform] | None:
        """The transforms to publish for this joint state, or None (within the period)."""
        last = self._last_ns
        if last is not None and last <= stamp_ns < last + self.period_ns:
            self.skipped += 1
            return None
        self._last_ns = stamp_ns
        self.published += 1
        return self.tree.transforms(q)


class TrialStart:
    """When an observer may join: once /clock has moved past the first time it showed.

    The plant publishes sample 1 only after sample 0 was answered (both modes; the bridge
    too), and by then every node's start-up wait for its readers (INTERFACES.md) is over, so
    a reader added later cannot stand in for the recorder. Sample 0's own /clock is too
    early: the controller may still be waiting for the recorder's command reader then.
    """

    def __init__(self) -> None:
        self._first_ns: int | None = None
        self.started = False

    def clock(self, ns: int) -> bool:
        """Feed a /clock time; True exactly once, when the trial is first seen running."""
        if self.started:
            return False
        if self._first_ns is None:
            self._first_ns = ns
            return False
        if ns != self._first_ns:
            self.started = True
        return self.started
