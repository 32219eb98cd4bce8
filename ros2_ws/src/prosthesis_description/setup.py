"""ament_python package prosthesis_description: the leg's URDF, its TF and /robot_description
(leg_description), and the Foxglove live view (live_view) with its layout."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from ament_setup import ament_python_setup  # noqa: E402

ament_python_setup("prosthesis_description", ("leg_description", "live_view"),
                   "URDF, TF and Foxglove live view of the prosthesis test robot")
