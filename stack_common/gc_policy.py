"""Python's garbage collector and a 1 kHz loop.

Measured here (a gc.callbacks probe in every process of ``launch.sh --plant
hardware``): a full (generation-2) collection walks every object left from start-up
— rclpy, numpy, numba, the message types — and took 17–63 ms, every few seconds, in
every node: 20–40 missed periods each time, and the stall that tipped the realtime
loop through the bridge into its safety stop. ``gc.freeze()`` after start-up moves
those objects to a permanent generation that collections no longer walk; the loop
itself creates few long-lived containers, so the remaining collections are short.
"""

from __future__ import annotations

import gc


def freeze_startup_heap() -> None:
    """Load the core's step kernels, collect once, then exempt every surviving object
    from later collections.

    Call when start-up is over, just before the loop. Objects allocated later are
    still collected.
    """
    from prosthesis_core.warm_up import load_step_kernels

    load_step_kernels()
    gc.collect()
    gc.freeze()
