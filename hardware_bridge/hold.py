"""``python -m hardware_bridge.hold``: hold the leg still, for bringing a rig up.

Before the adaptive controller drives a rig, a lab checks the link, the signs and the
safety layer with the leg held in one posture. This node answers every /joint_states
with a PD about the posture of the first state it sees, plus the model's gravity
torques (Eq. 1's g(q), the core's kernel at nominal parameters):

    u = g(q) + Kp (q_hold − q) − Kd q̇

A PD with gravity support tolerates the delays a real link adds, which the 1 kHz
adaptive controller does not (docs/hardware.md), so the fault tests use it as the
controller they kill.
"""

from __future__ import annotations

import sys

import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from prosthesis_core.bounds import RATE_HZ, Bound
from prosthesis_core.model import N_PARAMS, gravity_vector, parameter_vector
from prosthesis_core.params import GRAVITY, LegParams
from stack_common import contract as c
from stack_common.conversions import MessageRejected, command_msg, joint_state_from_msg
from stack_common.parameters import Spec, declare

HOLD_SPECS = (  # read-only: the hold is fixed while it runs
    Spec("kp", [20000.0, 300.0, 100.0], "PD stiffness about the held posture, hip_vertical, thigh, knee",
         Bound(0.0, 1e6, "N/m | N·m/rad", "50x the default at most: a stiffer hold on a rig link's "
               "delay oscillates", length=3), read_only=True),
    Spec("kd", [500.0, 15.0, 5.0], "PD damping, hip_vertical, thigh, knee",
         Bound(0.0, 1e5, "N·s/m | N·m·s/rad", "200x the default at most; >= 0 takes energy out",
               length=3), read_only=True),
    Spec("rate_hz", c.DEFAULT_RATE_HZ, "the plant's sample rate (stamps t_k = k / rate_hz)", RATE_HZ,
         read_only=True),
)


class HoldPosture(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__(c.HOLD_NODE, **c.with_own_clock(kwargs))
        values = declare(self, HOLD_SPECS)
        self.kp, self.kd = np.array(values["kp"]), np.array(values["kd"])
        self.rate_hz = values["rate_hz"]
        leg = LegParams().as_array()
        self._p = np.empty(N_PARAMS)
        parameter_vector(leg, self._p)
        self._gravity = float(leg[GRAVITY])
        self._g = np.empty(3)
        self.q_hold: np.ndarray | None = None
        self.pub = self.create_publisher(Float64MultiArray, c.COMMANDS, c.COMMAND_QOS)
        self.create_subscription(JointState, c.JOINT_STATES, self._on_state, c.STATE_QOS)

    def _on_state(self, msg: JointState) -> None:
        try:
            s = joint_state_from_msg(msg, self.rate_hz)
        except MessageRejected as exc:
            self.get_logger().warning(f"rejected: {exc}", throttle_duration_sec=1.0)
            return
        if self.q_hold is None:
            self.q_hold = s.q.copy()
            self.get_logger().info(f"holding {self.q_hold.tolist()}")
        # g(q) as the model writes it (M q̈ + C q̇ + g + R = u − Te): u = g holds the leg against gravity.
        gravity_vector(s.q, self._p, self._gravity, self._g)
        self.pub.publish(command_msg(self._g + self.kp * (self.q_hold - s.q) - self.kd * s.dq))


def main(args=None) -> int:
    from stack_common.node_main import run_node

    return run_node(HoldPosture, args)


if __name__ == "__main__":
    sys.exit(main())
