"""ament_python package prosthesis_nodes: the nodes, the real-time loop process, the hardware
bridge, the rig emulator, the tuner and the offline analysis, with the parameter files
(share/prosthesis_nodes/config)."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from ament_setup import ament_python_setup  # noqa: E402

ament_python_setup(
    "prosthesis_nodes",
    ("stack_contract", "stack_common", "sim_node", "controller_node", "control_loop", "reference_node",
     "recorder", "hardware_bridge", "rig_emulator", "tuner", "analysis"),
    "ROS 2 nodes of the prosthesis stack: simulated leg, adaptive impedance controller, the two in "
    "one real-time loop, gait reference, recorder, hardware bridge and rig emulator")
