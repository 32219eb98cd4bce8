"""The names leg_description publishes under (no rclpy: the live view and tests import them)."""

NODE_NAME = "leg_description"
ROBOT_DESCRIPTION = "robot_description"  # relative, as robot_state_publisher's
TF = "/tf"  # tf2's topics are absolute; two legs in one tree use frame_prefix
TF_STATIC = "/tf_static"
