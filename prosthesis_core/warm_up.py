"""Load the kernels a 1 kHz node calls before its loop starts, not at its first sample.

numba loads a cached kernel at its first call, and that creates many Python objects;
done inside the loop it costs the first samples milliseconds, and the objects lengthen
every later garbage collection (see stack_common.gc_policy). Scratch objects only: no
state anywhere is touched.
"""

from __future__ import annotations

import numpy as np

from .controller import AdaptiveImpedanceController, ControllerConfig
from .gait import SampledGait, load_gait, quintic_hermite
from .model import grf_joint_torque
from .params import LegParams, TreadmillParams
from .plant import PlantConfig, PlantSimulator


def load_step_kernels() -> None:
    """One controller sample, one plant period and one gait sample of each kind on scratch objects."""
    gait = load_gait()
    r = gait.sample(0.0)
    knots = np.array([0.0, 1.0])
    pieces = np.zeros((2, 3))
    SampledGait(knots, quintic_hermite(knots, pieces, pieces, pieces), gait.provenance).sample(0.5)
    plant = PlantSimulator(LegParams(), TreadmillParams(), PlantConfig(), r[:6])
    controller = AdaptiveImpedanceController(ControllerConfig())
    u = controller.step(plant.state[:3], plant.state[3:], plant.grf, r[:3], r[3:6], r[6:9])
    plant.step(u)
    grf_joint_torque(plant.state[:3], 0.0, 0.0, 0.4, 0.5, np.empty(3))
