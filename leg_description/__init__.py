"""leg_description: the leg as a robot model (URDF) and its TF, as robot_state_publisher does."""
