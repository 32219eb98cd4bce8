"""Offline analysis of recorded bags, without ROS: Table II, the paper's figures, the
robustness study (``python -m analysis``); the launch summary uses it too."""
