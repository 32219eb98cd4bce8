"""Every plant passes the same contract: sim_node (in-process, lockstep), sim_node composed
with the controller in one loop (in-process, lockstep and realtime), the hardware bridge
in front of the rig emulator (a separate process, loopback UDP), and the bridge composed
with the controller in front of the rig emulator (``python -m control_loop --plant hardware``,
a separate process as launch.sh starts it; the reference node in the test's process)."""

from __future__ import annotations

import numpy as np
import pytest
from plant_contract import PlantContract, PlantHandle, ProcessPlant
from rclpy.parameter import Parameter
from rig_helpers import DELAY_TOLERANT_GAINS_FILE

from control_loop.process import ComposedLoop, parse_options
from controller_node.node import ControllerNode
from hardware_bridge.node import NODE_NAME
from hardware_bridge.safety import SafetyConfig
from reference_node.node import ReferenceNode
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


class _ComposedPlant(_NodePlant):
    answers_itself = True


def _reference_node(context) -> ReferenceNode:
    """The reference node a composed plant's controller reads (its one reader)."""
    return ReferenceNode(context=context, parameter_overrides=[
        Parameter("use_sim_time", value=True), Parameter("wait_for_subscribers", value=1)])


def _composed_plant(context, mode: str, duration_s: float) -> _ComposedPlant:
    """sim_node and controller_node composed (control_loop), with the reference node."""
    reference = _reference_node(context)
    # Lockstep waits for each reference as launch.sh's lockstep does (2 s, not 50 ms).
    relaxed = [Parameter("state_timeout_s", value=2.0), Parameter("reference_timeout_s", value=2.0)] \
        if mode == "lockstep" else []
    controller = ControllerNode(composed=True, context=context, parameter_overrides=[
        Parameter("use_sim_time", value=True), Parameter("wait_for_subscribers", value=1), *relaxed])
    sim = SimNode(composed=True, context=context, parameter_overrides=[
        Parameter("mode", value=mode), Parameter("duration_s", value=duration_s)])
    ComposedLoop(sim, controller, parse_options([]))
    plant = _ComposedPlant(sim, c.SIM_NODE, realtime=mode == "realtime",
                           on_stop=lambda: (controller.destroy_node(), reference.destroy_node()))
    plant.nodes = [sim, controller, reference]
    return plant


class TestComposedLockstepContract(PlantContract):
    domain_id = 114

    def start_plant(self, context, duration_s):
        return _composed_plant(context, "lockstep", duration_s)


class TestComposedRealtimeContract(PlantContract):
    domain_id = 116

    def start_plant(self, context, duration_s):
        return _composed_plant(context, "realtime", duration_s)


class TestBridgeEmulatorContract(PlantContract):
    domain_id = 112

    def start_plant(self, context, duration_s):
        rig = EmulatorProcess().start()
        plant = ProcessPlant(["hardware_bridge", "--ros-args", "-p", f"rig_port:={rig.port}",
                              "-p", f"duration_s:={duration_s}"], NODE_NAME, self.domain_id, on_stop=rig.stop)
        plant.effort_limit = np.array(SafetyConfig().effort_limit)
        return plant


class TestComposedBridgeContract(PlantContract):
    """``python -m control_loop --plant hardware`` with launch.sh's flags for it: the bridge's
    parameters per node, the controller's from the delay-tolerant gains (launch.sh's default
    for the hardware plant) and on sim time; its one reader of each topic is the test."""

    domain_id = 118

    def start_plant(self, context, duration_s):
        rig = EmulatorProcess().start()
        reference = _reference_node(context)
        plant = ProcessPlant(
            ["control_loop", "--plant", "hardware", "--bridge", f"rig_port={rig.port}",
             "--bridge", f"duration_s={duration_s}", "--controller", "use_sim_time=true",
             "--controller", "wait_for_subscribers=1",
             "--ros-args", "--params-file", str(DELAY_TOLERANT_GAINS_FILE)],
            NODE_NAME, self.domain_id, nodes=[reference], answers_itself=True,
            on_stop=lambda: (reference.destroy_node(), rig.stop()))
        plant.effort_limit = np.array(SafetyConfig().effort_limit)
        return plant
