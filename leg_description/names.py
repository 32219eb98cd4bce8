"""The names leg_description publishes under (no rclpy: the live view and tests import them).

Relative, like the stack's topics (``stack_common.contract``): at the root they are
robot_state_publisher's and tf2's ``/robot_description``, ``/tf`` and ``/tf_static``; in a
namespace they move with the leg (``/leg1/tf``: the multi-robot ``-r /tf:=tf`` convention),
so two legs in one graph keep two trees. ``frame_prefix`` puts them in one tree instead.
"""

NODE_NAME = "leg_description"
ROBOT_DESCRIPTION = "robot_description"
TF = "tf"
TF_STATIC = "tf_static"
