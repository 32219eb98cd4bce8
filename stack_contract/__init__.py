"""The stack's topic contract (ros2_ws/INTERFACES.md) as plain Python, without rclpy."""
