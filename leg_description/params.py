"""leg_description's ROS parameters (``stack_common.parameters`` specs), apart from the node
so the parameter table of INTERFACES.md is built without tf2_msgs."""

from __future__ import annotations

from prosthesis_core.bounds import Bound
from stack_common.parameters import Spec

DEFAULT_PUBLISH_FREQUENCY_HZ = 20.0  # robot_state_publisher's default

LEG_DESCRIPTION_SPECS = (  # all read-only: the model and its frames are fixed while it runs
    Spec("robot_description", "", "URDF XML of the leg (\"\": the model of Table I, python -m "
         "leg_description.urdf)", read_only=True),
    Spec("publish_frequency", DEFAULT_PUBLISH_FREQUENCY_HZ, "most /tf messages a second of joint-state time",
         Bound(0.0, 10000.0, "Hz", "robot_state_publisher's 20 Hz by default; above 10 kHz, the fastest "
               "loop, there are no more joint states to publish from", low_open=True), read_only=True),
    Spec("frame_prefix", "", "prefix of every frame id (two legs in one TF tree)", read_only=True),
    Spec("start_on_clock", False, "read /joint_states only once the namespace's clock shows the trial past "
         "sample 0 (no start-up wait counts this node then)", read_only=True),
)


def observer_specs() -> dict[str, tuple[Spec, ...]]:
    """The parameters of this package's nodes, by node name (the table of INTERFACES.md)."""
    from live_view.params import LIVE_VIEW_SPECS
    from live_view.params import NODE_NAME as LIVE_VIEW_NODE

    from .names import NODE_NAME

    return {NODE_NAME: LEG_DESCRIPTION_SPECS, LIVE_VIEW_NODE: LIVE_VIEW_SPECS}


if __name__ == "__main__":  # python -m leg_description.params: the observers' table of INTERFACES.md
    from stack_common.parameters import markdown_table

    print(markdown_table(observer_specs()))
