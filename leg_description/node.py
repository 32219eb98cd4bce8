"""leg_description: /robot_description and TF from /joint_states, as robot_state_publisher does.

* ``robot_description`` (std_msgs/String, reliable, transient local, depth 1): the URDF,
  once; a late subscriber (Foxglove, RViz) still gets it.
* ``/tf_static`` (tf2_msgs/TFMessage, transient local): the fixed joints, foot sole and
  treadmill, so the /grf frame ``treadmill`` hangs in the same tree as the leg.
* ``/tf``: the moving joints at the stamp of the joint state they come from, at most
  ``publish_frequency`` Hz of that stamp's time (``leg_description.session``).

Off the control loop's critical path: /joint_states is read best effort, keep last 1, so the
plant's writer neither waits for this node nor keeps samples for it; states that arrive
while this node is busy are superseded, not queued. With ``start_on_clock`` (launch.sh sets
it) the node reads /joint_states only once /clock shows the trial running (past sample 0,
``session.TrialStart``), so it is never one of the readers a node waits for at start-up. A malformed
state is rejected and counted by reason on /diagnostics, never published.
"""

from __future__ import annotations

import sys

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import TransformStamped
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from tf2_msgs.msg import TFMessage

from stack_common import contract as c
from stack_common.diagnostics import OK, WARN, RejectCounter, diagnostic_cdr
from stack_common.parameters import declare
from stack_common.ros_time import steady_clock
from stack_contract.cdr import CdrError, read_clock
from stack_contract.samples import MessageRejected, joint_state_from_cdr

from .kinematics import Transform, UrdfError
from .names import NODE_NAME, ROBOT_DESCRIPTION, TF, TF_STATIC
from .params import LEG_DESCRIPTION_SPECS
from .session import DescriptionSession, TrialStart
from .urdf import leg_urdf

# robot_state_publisher's and tf2_ros's profiles, so RViz, Foxglove and tf2 listeners match.
DESCRIPTION_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
TF_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                    durability=DurabilityPolicy.VOLATILE)
TF_STATIC_QOS = DESCRIPTION_QOS
JOINT_STATES_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                              reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE)


def _transform_msg(t: Transform, stamp_ns: int, prefix: str) -> TransformStamped:
    msg = TransformStamped()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    msg.header.frame_id = prefix + t.parent
    msg.child_frame_id = prefix + t.child
    msg.transform.translation.x, msg.transform.translation.y, msg.transform.translation.z = t.translation
    r = msg.transform.rotation
    r.x, r.y, r.z, r.w = t.rotation
    return msg


class LegDescriptionNode(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **c.with_own_clock(kwargs))
        values = declare(self, LEG_DESCRIPTION_SPECS)
        urdf, frequency = values["robot_description"], values["publish_frequency"]
        self.frame_prefix = values["frame_prefix"]
        start_on_clock = values["start_on_clock"]
        try:
            self.session = DescriptionSession(urdf or leg_urdf(), float(frequency))
        except UrdfError as exc:
            raise ValueError(f"robot_description: {exc}") from None
        self.rejects = RejectCounter(self.get_logger().warning)
        self.received = 0
        self.pub_description = self.create_publisher(String, ROBOT_DESCRIPTION, DESCRIPTION_QOS)
        self.pub_static = self.create_publisher(TFMessage, TF_STATIC, TF_STATIC_QOS)
        self.pub_tf = self.create_publisher(TFMessage, TF, TF_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, c.DIAGNOSTICS, c.DIAGNOSTICS_QOS)
        self.pub_description.publish(String(data=self.session.urdf_xml))
        self.pub_static.publish(TFMessage(transforms=[
            _transform_msg(t, 0, self.frame_prefix) for t in self.session.static_transforms()]))
        self._clock_sub = None
        self._trial = TrialStart()
        if start_on_clock:
            self._clock_sub = self.create_subscription(Clock, c.CLOCK, self._on_clock, c.CLOCK_QOS, raw=True)
        else:
            self._read_joint_states()
        self.create_timer(0.5, self._publish_diagnostics, clock=steady_clock())
        self.get_logger().info(f"robot '{self.session.tree.robot_name}', /tf at most {float(frequency):g} Hz")

    def _read_joint_states(self) -> None:
        self.create_subscription(JointState, c.JOINT_STATES, self._on_joint_state, JOINT_STATES_QOS, raw=True)

    def _on_clock(self, data: bytes) -> None:
        try:
            ns = read_clock(data)
        except CdrError:
            return
        if self._clock_sub is not None and self._trial.clock(ns):
            self.destroy_subscription(self._clock_sub)
            self._clock_sub = None
            self._read_joint_states()

    def _on_joint_state(self, data: bytes) -> None:
        try:
            sample = joint_state_from_cdr(data, c.DEFAULT_RATE_HZ)  # only the stamp is used, not k
        except MessageRejected as exc:
            self.rejects.reject(exc.reason, exc.detail)
            return
        self.received += 1
        transforms = self.session.on_joint_state(sample.stamp_ns, sample.q)
        if transforms is not None:
            self.pub_tf.publish(TFMessage(transforms=[
                _transform_msg(t, sample.stamp_ns, self.frame_prefix) for t in transforms]))

    def _publish_diagnostics(self) -> None:
        values = {"joint_states_received": self.received, "tf_published": self.session.published,
                  "tf_skipped": self.session.skipped, **self.rejects.values()}
        level = WARN if self.rejects.total else OK
        message = "publishing" if self.received else "waiting for /joint_states"
        stamp = self.get_clock().now().nanoseconds
        self.pub_diag.publish(diagnostic_cdr(stamp, NODE_NAME, level, message, values))


def main(args=None) -> int:
    from stack_common.node_main import run_node

    return run_node(LegDescriptionNode, args)


if __name__ == "__main__":
    sys.exit(main())
