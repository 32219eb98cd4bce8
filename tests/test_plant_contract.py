"""Both plants pass the same contract: sim_node (in-process, lockstep) and the
hardware bridge in front of the rig emulator (a separate process, loopback UDP)."""

from __future__ import annotations

import numpy as np
import pytest
from plant_contract import PlantContract, PlantHandle, ProcessPlant
from rclpy.parameter import Parameter

from hardware_bridge.node import NODE_NAME
from hardware_bridge.safety import SafetyConfig
from rig_emulator.process import EmulatorProcess
from sim_node.node import SimNode
from stack_common import contract as c

pytestmark = pytest.mark.processes  # starts the stack's processes (make test-fast skips it)


class _NodePlant(PlantHandle):
    def __init__(self, node, node_name: str, realtime: bool, on_stop=None) -> None:
        self.node, self.node_name, self.realtime, self.nodes = node, node_name, realtime, [node]
        self._on_stop = on_stop

    def finished(self) -> bool:
        return self.node.done.done()

    def stop(self) -> None:
        self.node.destroy_node()
        if self._on_stop:
            self._on_stop()


class TestSimLockstepContract(PlantContract):
    domain_id = 110

    def start_plant(self, context, duration_s):
        node = SimNode(context=context, parameter_overrides=[
            Parameter("mode", value="lockstep"), Parameter("duration_s", value=duration_s)])
        return _NodePlant(node, c.SIM_NODE, realtime=False)


class TestBridgeEmulatorContract(PlantContract):
    domain_id = 112

    def start_plant(self, context, duration_s):
        rig = EmulatorProcess().start()
        plant = ProcessPlant(["hardware_bridge", "--ros-args", "-p", f"rig_port:={rig.port}",
                              "-p", f"duration_s:={duration_s}"], NODE_NAME, self.domain_id, on_stop=rig.stop)
        plant.effort_limit = np.array(SafetyConfig().effort_limit)
        return plant
