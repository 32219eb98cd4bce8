"""ament_python package prosthesis_core: the pure numerical core (no rclpy) and the bundled gait."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from ament_setup import ament_python_setup  # noqa: E402

ament_python_setup("prosthesis_core", ("prosthesis_core",),
                   "Leg model, controller, gait reference, cost and PSO of the prosthesis stack (no ROS)")
