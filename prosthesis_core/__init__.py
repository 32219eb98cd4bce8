"""Pure numerical core of the prosthesis control stack (never imports rclpy).

Azimi, Simon and Richter, "Robust Adaptive Impedance Control of a Prosthetic Leg",
ASME DSCC 2015: leg model and treadmill contact (Eqs. 1–7, 13–15), target impedance
model and adaptive sliding controller (Eqs. 8–12, 20–27), cost (Eqs. 30–34).
"""

from .kernel_cache import kernels_cached_by_source

# Every module with compiled kernels is defined here, so that their cache is keyed
# by the whole core's source (see kernel_cache).
with kernels_cached_by_source():
    from . import closed_loop, controller, cost, gait, model, plant, stability  # noqa: F401
